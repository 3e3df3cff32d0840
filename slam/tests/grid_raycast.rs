//! The grid traversal against an exact reference: for every cell in the segment's bounding
//! box, does the closed segment meet the half-open cell `[i, i+1) × [j, j+1)`? Decided in
//! exact rational arithmetic on the sub-cell lattice, so the comparison has no tolerance and
//! covers the cases a sampled reference misses: segments along grid lines, through cell
//! corners, starting or ending on boundaries, in negative coordinates.

use fleetmap_slam::grid::{CellIndex, CellRay, CellRect, SUBCELLS_PER_CELL, SubcellPoint, cell_of_point};
use nalgebra::Vector2;
use proptest::prelude::*;
use std::cmp::Ordering;

const S: i64 = SUBCELLS_PER_CELL;

/// A bound on the segment parameter `t = num / den` (den > 0), open or closed.
#[derive(Debug, Clone, Copy)]
struct Bound {
    num: i128,
    den: i128,
    open: bool,
}

fn cmp(a: &Bound, b: &Bound) -> Ordering {
    (a.num * b.den).cmp(&(b.num * a.den))
}

/// `{t : lo ≤ p0 + t·d < hi}` on one axis, as (lower, upper) bounds; `None` if empty for all t.
fn axis_interval(p0: i64, d: i64, lo: i64, hi: i64) -> Option<(Option<Bound>, Option<Bound>)> {
    let (p0, d, lo, hi) = (i128::from(p0), i128::from(d), i128::from(lo), i128::from(hi));
    match d.cmp(&0) {
        Ordering::Equal => (lo <= p0 && p0 < hi).then_some((None, None)),
        // t ≥ (lo − p0)/d and t < (hi − p0)/d.
        Ordering::Greater => Some((
            Some(Bound { num: lo - p0, den: d, open: false }),
            Some(Bound { num: hi - p0, den: d, open: true }),
        )),
        // t > (p0 − hi)/|d| and t ≤ (p0 − lo)/|d|.
        Ordering::Less => Some((
            Some(Bound { num: p0 - hi, den: -d, open: true }),
            Some(Bound { num: p0 - lo, den: -d, open: false }),
        )),
    }
}

/// Exact: does the closed segment from `a` to `b` meet cell `c`?
fn segment_meets_cell(a: SubcellPoint, b: SubcellPoint, c: CellIndex) -> bool {
    let (x0, y0) = (i64::from(c.x) * S, i64::from(c.y) * S);
    let Some((lx, ux)) = axis_interval(a.x, b.x - a.x, x0, x0 + S) else { return false };
    let Some((ly, uy)) = axis_interval(a.y, b.y - a.y, y0, y0 + S) else { return false };
    let mut lower = Bound { num: 0, den: 1, open: false };
    let mut upper = Bound { num: 1, den: 1, open: false };
    for l in [lx, ly].into_iter().flatten() {
        match cmp(&l, &lower) {
            Ordering::Greater => lower = l,
            Ordering::Equal => lower.open |= l.open,
            Ordering::Less => {}
        }
    }
    for u in [ux, uy].into_iter().flatten() {
        match cmp(&u, &upper) {
            Ordering::Less => upper = u,
            Ordering::Equal => upper.open |= u.open,
            Ordering::Greater => {}
        }
    }
    match cmp(&lower, &upper) {
        Ordering::Less => true,
        Ordering::Equal => !lower.open && !upper.open,
        Ordering::Greater => false,
    }
}

fn check_against_reference(a: SubcellPoint, b: SubcellPoint) -> Result<(), TestCaseError> {
    let cells: Vec<CellIndex> = CellRay::new(a, b).collect();
    prop_assert_eq!(cells.first().copied(), Some(a.cell()));
    prop_assert_eq!(cells.last().copied(), Some(b.cell()));
    // Ordered from start to end: each step moves one cell along x, y or both, towards the end.
    let (sx, sy) = ((b.x - a.x).signum() as i32, (b.y - a.y).signum() as i32);
    for w in cells.windows(2) {
        let (dx, dy) = (w[1].x - w[0].x, w[1].y - w[0].y);
        prop_assert!((dx == 0 || dx == sx) && (dy == 0 || dy == sy) && (dx, dy) != (0, 0), "step {:?}", w);
    }
    let expected: Vec<CellIndex> =
        CellRect::spanning(a.cell(), b.cell()).cells().filter(|&c| segment_meets_cell(a, b, c)).collect();
    let mut got = cells.clone();
    got.sort();
    let mut expected_sorted = expected;
    expected_sorted.sort();
    prop_assert_eq!(got, expected_sorted, "segment {:?} -> {:?}", a, b);
    Ok(())
}

/// Coordinates in sub-cells over ±6 cells, half of them snapped to cell boundaries.
fn coordinate() -> impl Strategy<Value = i64> {
    prop_oneof![
        -6 * S..6 * S,
        (-6i64..6).prop_map(|k| k * S),
        (-6i64..6, -2i64..=2).prop_map(|(k, e)| k * S + e)
    ]
}

fn point() -> impl Strategy<Value = SubcellPoint> {
    (coordinate(), coordinate()).prop_map(|(x, y)| SubcellPoint { x, y })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(4000))]

    #[test]
    fn traversal_matches_exact_reference(a in point(), b in point()) {
        check_against_reference(a, b)?;
    }

    #[test]
    fn axis_aligned_traversal_matches_exact_reference(a in point(), len in -6 * S..6 * S, vertical in any::<bool>()) {
        let b = if vertical { SubcellPoint { x: a.x, y: a.y + len } } else { SubcellPoint { x: a.x + len, y: a.y } };
        check_against_reference(a, b)?;
    }

    #[test]
    fn diagonal_traversal_matches_exact_reference(a in point(), len in -6 * S..6 * S, flip in any::<bool>()) {
        // |dx| = |dy|: through cell corners whenever the start is on a diagonal of the lattice.
        let b = SubcellPoint { x: a.x + len, y: if flip { a.y - len } else { a.y + len } };
        check_against_reference(a, b)?;
    }

    #[test]
    fn snapping_agrees_with_cell_of_point(x in -50.0f64..50.0, y in -50.0f64..50.0, r in 0.01f64..0.5) {
        let p = Vector2::new(x, y);
        prop_assert_eq!(SubcellPoint::from_world(&p, r).map(|s| s.cell()), cell_of_point(&p, r));
    }
}

#[test]
fn long_ray_stays_exact_and_connected() {
    // 1 km at 5 cm: 20,000 cells. The incremental keys must neither drift nor overflow.
    let a = SubcellPoint::from_world(&Vector2::new(-500.3, -2.7), 0.05).unwrap();
    let b = SubcellPoint::from_world(&Vector2::new(499.9, 311.1), 0.05).unwrap();
    let cells: Vec<CellIndex> = CellRay::new(a, b).collect();
    assert_eq!(cells.last().copied(), Some(b.cell()));
    let (dx, dy) = ((b.cell().x - a.cell().x) as usize, (b.cell().y - a.cell().y) as usize);
    // Without corner crossings a traversal takes |Δx| + |Δy| steps.
    assert!(cells.len() <= dx + dy + 1 && cells.len() > dx.max(dy), "{} cells", cells.len());
    // Spot-check cells against the exact test.
    for &c in cells.iter().step_by(97) {
        assert!(segment_meets_cell(a, b, c), "{c:?}");
    }
}
