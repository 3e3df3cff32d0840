//! Initial poses for vertices that have none, by chaining relative measurements.
//!
//! Files such as CSAIL and manhattan carry only edges. Composing the odometry edges
//! `i → i+1` from the anchor gives the dead-reckoning trajectory, the usual starting point
//! for batch optimization (it is what g2o and the tutorial of Grisetti et al. 2010 start
//! from). Where the odometry chain breaks, any other edge from an already placed vertex is
//! used, so every vertex connected to the anchor gets a pose: a spanning tree that prefers
//! odometry edges.

use super::{BetweenEdge, PoseGraphError, VertexId};
use crate::geometry::Pose2;
use std::collections::{BTreeMap, BTreeSet, VecDeque};

/// An odometry edge links consecutive ids (in either direction).
fn is_odometry(edge: &BetweenEdge) -> bool {
    edge.from.abs_diff(edge.to) == 1
}

/// Places the far end of `edge` from its placed end `placed`, or `None` if `edge` does not
/// touch `placed`.
fn propagate(edge: &BetweenEdge, placed: VertexId, world_from_placed: &Pose2) -> Option<(VertexId, Pose2)> {
    if edge.from == placed {
        Some((edge.to, world_from_placed.compose(&edge.from_from_to)))
    } else if edge.to == placed {
        Some((edge.from, world_from_placed.compose(&edge.from_from_to.inverse())))
    } else {
        None
    }
}

/// Returns a pose for every vertex in `known` or referenced by `edges`: the known poses
/// unchanged, the others by composing edges outward from the known ones, odometry edges
/// (`|i − j| = 1`) first. With no known pose, the smallest referenced id is put at the
/// identity.
///
/// Errors with [`PoseGraphError::Disconnected`] if some vertex cannot be reached.
pub fn initialize_by_odometry_chain(
    known: &BTreeMap<VertexId, Pose2>,
    edges: &[BetweenEdge],
) -> Result<BTreeMap<VertexId, Pose2>, PoseGraphError> {
    let all_ids: BTreeSet<VertexId> =
        known.keys().copied().chain(edges.iter().flat_map(|e| [e.from, e.to])).collect();
    let mut poses = known.clone();
    if poses.is_empty() {
        match all_ids.first() {
            Some(&first) => {
                poses.insert(first, Pose2::identity());
            }
            None => return Ok(poses),
        }
    }
    let mut odometry_edges_of: BTreeMap<VertexId, Vec<usize>> = BTreeMap::new();
    for (k, edge) in edges.iter().enumerate().filter(|(_, e)| is_odometry(e)) {
        odometry_edges_of.entry(edge.from).or_default().push(k);
        odometry_edges_of.entry(edge.to).or_default().push(k);
    }
    let mut frontier: VecDeque<VertexId> = poses.keys().copied().collect();
    loop {
        while let Some(placed) = frontier.pop_front() {
            let world_from_placed = poses[&placed];
            for &k in odometry_edges_of.get(&placed).map(Vec::as_slice).unwrap_or_default() {
                if let Some((other, world_from_other)) = propagate(&edges[k], placed, &world_from_placed)
                    && !poses.contains_key(&other)
                {
                    poses.insert(other, world_from_other);
                    frontier.push_back(other);
                }
            }
        }
        if poses.len() == all_ids.len() {
            return Ok(poses);
        }
        // The odometry chain is exhausted: bridge with the first edge (in file order) from a
        // placed vertex to an unplaced one, then follow odometry again from there.
        let bridge = edges.iter().find_map(|edge| match (poses.get(&edge.from), poses.get(&edge.to)) {
            (Some(world_from_placed), None) => propagate(edge, edge.from, world_from_placed),
            (None, Some(world_from_placed)) => propagate(edge, edge.to, world_from_placed),
            _ => None,
        });
        match bridge {
            Some((other, world_from_other)) => {
                poses.insert(other, world_from_other);
                frontier.push_back(other);
            }
            None => {
                let unreached: Vec<VertexId> =
                    all_ids.iter().filter(|id| !poses.contains_key(id)).copied().collect();
                return Err(PoseGraphError::Disconnected { count: unreached.len(), example: unreached[0] });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;

    fn edge(from: VertexId, to: VertexId, z: Pose2) -> BetweenEdge {
        BetweenEdge { from, to, from_from_to: z, information: Matrix3::identity() }
    }

    fn close(a: &Pose2, b: &Pose2) -> bool {
        (a.x - b.x).abs() < 1e-12
            && (a.y - b.y).abs() < 1e-12
            && crate::wrap_angle(a.theta - b.theta).abs() < 1e-12
    }

    #[test]
    fn chains_odometry_and_prefers_it_over_loop_closures() {
        let step = Pose2::new(1.0, 0.0, std::f64::consts::FRAC_PI_2);
        // The loop closure 0 -> 3 listed first lies (it says 3 is at 10 m): odometry must win.
        let edges = vec![
            edge(0, 3, Pose2::new(10.0, 0.0, 0.0)),
            edge(0, 1, step),
            edge(1, 2, step),
            edge(3, 2, step.inverse()),
        ];
        let poses = initialize_by_odometry_chain(&BTreeMap::new(), &edges).unwrap();
        let mut expected = Pose2::identity();
        for id in 0..4 {
            assert!(close(&poses[&id], &expected), "vertex {id}: {:?} vs {expected:?}", poses[&id]);
            expected = expected.compose(&step);
        }
    }

    #[test]
    fn bridges_a_broken_chain_and_keeps_known_poses() {
        let known = BTreeMap::from([(5, Pose2::new(2.0, 3.0, 1.0))]);
        // 5 -> 6 odometry, then 6 -> 9 is the only way to 9, then 9 -> 10 odometry again.
        let edges = vec![
            edge(5, 6, Pose2::new(1.0, 0.0, 0.0)),
            edge(6, 9, Pose2::new(0.0, 2.0, 0.5)),
            edge(9, 10, Pose2::new(1.0, 1.0, 0.0)),
        ];
        let poses = initialize_by_odometry_chain(&known, &edges).unwrap();
        assert_eq!(poses[&5], known[&5]);
        let p6 = known[&5].compose(&edges[0].from_from_to);
        let p9 = p6.compose(&edges[1].from_from_to);
        assert!(close(&poses[&9], &p9));
        assert!(close(&poses[&10], &p9.compose(&edges[2].from_from_to)));
    }

    #[test]
    fn reports_disconnected_vertices() {
        let known = BTreeMap::from([(0, Pose2::identity())]);
        let edges = vec![edge(0, 1, Pose2::identity()), edge(7, 8, Pose2::identity())];
        assert_eq!(
            initialize_by_odometry_chain(&known, &edges),
            Err(PoseGraphError::Disconnected { count: 2, example: 7 })
        );
    }
}
