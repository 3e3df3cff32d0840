//! A spatial hash over landmark *slots* shared by all particles, for candidate search in data
//! association and for "which landmarks should the sensor have seen?" (negative evidence).
//!
//! Each particle has its own estimate of a slot's position, so no single point can be indexed
//! exactly. Instead every slot is indexed at an *anchor* (its first estimated position) and
//! carries a *spread*: the largest distance of any particle's estimate from the anchor, ever.
//! Every estimate of slot `s` lies within `spread[s]` of `anchor[s]`, so a query "all
//! estimates within `r` of `c`" is answered conservatively by "anchors within `r + spread[s]`
//! of `c`" — no landmark is missed, and the caller filters the candidates with each
//! particle's own estimate. Spreads only grow (O(1) bookkeeping per landmark write); a map
//! whose estimates drift far from their anchors makes queries visit more cells, not wrong.

use nalgebra::Vector2;
use std::collections::HashMap;

/// Uniform-grid index of slot anchors; see the [module documentation](self).
#[derive(Debug, Clone)]
pub(crate) struct SlotIndex {
    cell_m: f64,
    cells: HashMap<(i64, i64), Vec<u32>>,
    anchors: Vec<Vector2<f64>>,
    spreads: Vec<f64>,
    max_spread_m: f64,
}

impl SlotIndex {
    /// An empty index with square cells of side `cell_m` (finite, > 0; checked by the caller).
    pub(crate) fn new(cell_m: f64) -> Self {
        Self { cell_m, cells: HashMap::new(), anchors: Vec::new(), spreads: Vec::new(), max_spread_m: 0.0 }
    }

    fn cell_of(&self, p: &Vector2<f64>) -> (i64, i64) {
        // `as` saturates, so absurd coordinates land in a valid (crowded) edge cell.
        ((p.x / self.cell_m).floor() as i64, (p.y / self.cell_m).floor() as i64)
    }

    /// Indexes the next slot (slots are dense: `slot == self.len()`) at `anchor_m`.
    pub(crate) fn push(&mut self, slot: u32, anchor_m: Vector2<f64>) {
        debug_assert_eq!(slot as usize, self.anchors.len());
        let cell = self.cell_of(&anchor_m);
        self.cells.entry(cell).or_default().push(slot);
        self.anchors.push(anchor_m);
        self.spreads.push(0.0);
    }

    /// Records that some particle's estimate of `slot` is at `position_m`.
    pub(crate) fn note(&mut self, slot: u32, position_m: &Vector2<f64>) {
        let s = slot as usize;
        let d = (position_m - self.anchors[s]).norm();
        if d > self.spreads[s] {
            self.spreads[s] = d;
            self.max_spread_m = self.max_spread_m.max(d);
        }
    }

    /// Appends every slot some particle may estimate within `radius_m` of `center_m`, sorted.
    pub(crate) fn near(&self, center_m: &Vector2<f64>, radius_m: f64, out: &mut Vec<u32>) {
        let start = out.len();
        if self.anchors.is_empty() || radius_m.is_nan() || radius_m < 0.0 {
            return;
        }
        let reach = radius_m + self.max_spread_m;
        let mut visit = |slots: &Vec<u32>| {
            out.extend(slots.iter().copied().filter(|&s| {
                let r = radius_m + self.spreads[s as usize];
                (self.anchors[s as usize] - center_m).norm_squared() <= r * r
            }));
        };
        let (x0, y0) = self.cell_of(&(center_m - Vector2::repeat(reach)));
        let (x1, y1) = self.cell_of(&(center_m + Vector2::repeat(reach)));
        let span = (x1.saturating_sub(x0) as f64 + 1.0) * (y1.saturating_sub(y0) as f64 + 1.0);
        if span > self.cells.len() as f64 {
            self.cells.values().for_each(&mut visit);
        } else {
            for cx in x0..=x1 {
                for cy in y0..=y1 {
                    if let Some(slots) = self.cells.get(&(cx, cy)) {
                        visit(slots);
                    }
                }
            }
        }
        out[start..].sort_unstable();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn queries_are_conservative_under_drift() {
        let mut index = SlotIndex::new(2.0);
        index.push(0, Vector2::new(0.0, 0.0));
        index.push(1, Vector2::new(10.0, 0.0));
        let mut out = Vec::new();
        index.near(&Vector2::new(9.0, 0.0), 1.5, &mut out);
        assert_eq!(out, vec![1]);
        // Some particle believes slot 0 is at (6, 0): a query near there must return it.
        index.note(0, &Vector2::new(6.0, 0.0));
        out.clear();
        index.near(&Vector2::new(7.0, 0.0), 1.5, &mut out);
        assert_eq!(out, vec![0]);
        out.clear();
        index.near(&Vector2::new(0.0, 100.0), 1.0, &mut out);
        assert!(out.is_empty());
        out.clear();
        index.near(&Vector2::new(0.0, 0.0), 1e9, &mut out);
        assert_eq!(out, vec![0, 1]);
    }
}
