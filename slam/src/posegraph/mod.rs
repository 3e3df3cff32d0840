//! SE(2) pose-graph optimization: vertices are robot poses `world_from_robot`, edges are
//! relative-pose measurements with an information matrix, and the optimum minimizes
//! `χ² = Σ_ij e_ijᵀ Ω_ij e_ij` (Grisetti, Kümmerle, Stachniss, Burgard, "A tutorial on
//! graph-based SLAM", IEEE ITS Magazine 2010, eq. (4)).
//!
//! - [`PoseGraph`]: vertices (id → pose, fixed flag) and [`BetweenEdge`]s, validated on entry.
//! - `between`: the edge error `t2v(Z_ij⁻¹ (X_i⁻¹ X_j))` with analytic Jacobians.
//! - `solver`: Gauss–Newton and Levenberg–Marquardt on the sparse normal equations
//!   `H Δ = −b`, factorized by faer's sparse Cholesky with an AMD ordering ([`optimize`]).
//! - `init`: initial poses for vertices that have none, along the odometry chain
//!   ([`initialize_by_odometry_chain`]).
//! - `g2o`: the g2o 2D text format (`VERTEX_SE2`, `EDGE_SE2`, `FIX`), parsed from a string or
//!   a `BufRead` and written to any `fmt::Write` ([`parse_g2o`], [`write_g2o`]).
//!
//! Gauge: χ² is invariant to moving every pose by the same rigid transform, so at least one
//! vertex must be held fixed. Vertices flagged fixed stay where they are; if none is, the
//! vertex with the smallest id is held fixed (as g2o and GTSAM's prior on the first pose do).
//!
//! The module does no I/O: callers read files and pass their text in.

mod between;
mod g2o;
mod init;
mod solver;

pub use between::{BetweenLinearization, between_error, linearize_between};
pub use g2o::{G2oDocument, G2oError, parse_g2o, pose_graph_from_g2o, read_g2o, to_g2o_string, write_g2o};
pub use init::initialize_by_odometry_chain;
pub use solver::{
    Algorithm, IterationReport, OptimizationReport, SolverConfig, Termination, edge_chi2, optimize,
};

use crate::geometry::Pose2;
use nalgebra::Matrix3;
use std::collections::BTreeMap;
use thiserror::Error;

/// A vertex identifier, as in the g2o format.
pub type VertexId = u64;

/// A relative-pose measurement between two vertices.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BetweenEdge {
    /// The vertex whose frame the measurement is expressed in.
    pub from: VertexId,
    /// The measured vertex.
    pub to: VertexId,
    /// `Z_ij = from_from_to`: pose `to` in the frame of pose `from`.
    pub from_from_to: Pose2,
    /// `Ω_ij`, the inverse covariance of the measurement in `(x, y, θ)` order; symmetric
    /// positive semidefinite.
    pub information: Matrix3<f64>,
}

impl BetweenEdge {
    /// Checks that the measurement is finite and the information matrix finite, symmetric
    /// and positive semidefinite, without looking at the graph.
    pub fn validate(&self) -> Result<(), PoseGraphError> {
        let edge = (self.from, self.to);
        if self.from == self.to {
            return Err(PoseGraphError::SelfLoop { id: self.from });
        }
        if !self.from_from_to.is_finite() {
            return Err(PoseGraphError::NonFiniteMeasurement { edge });
        }
        if self.information.iter().any(|v| !v.is_finite()) {
            return Err(PoseGraphError::NonFiniteInformation { edge });
        }
        let scale = self.information.abs().max();
        // Symmetry is checked relative to the largest entry: text files print 6 digits.
        let asymmetry = (self.information - self.information.transpose()).abs().max();
        if asymmetry > 1e-9 * scale {
            return Err(PoseGraphError::InformationNotSymmetric { edge, asymmetry });
        }
        let min_eigenvalue = self.information.symmetric_eigenvalues().min();
        // A tolerance relative to the scale: an exactly singular (rank-deficient) information
        // computes as a tiny negative eigenvalue in floating point.
        if min_eigenvalue < -1e-9 * scale {
            return Err(PoseGraphError::InformationNotPositiveSemidefinite { edge, min_eigenvalue });
        }
        Ok(())
    }
}

/// One pose of the graph.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Vertex {
    /// The current estimate.
    pub world_from_robot: Pose2,
    /// Held constant by the optimizer (an anchor of the gauge).
    pub fixed: bool,
}

/// Everything that can be wrong with a pose graph or its optimization.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum PoseGraphError {
    /// A vertex id was added twice.
    #[error("vertex {id} already exists")]
    DuplicateVertex {
        /// The repeated id.
        id: VertexId,
    },
    /// A vertex pose contained NaN or ±∞.
    #[error("vertex {id}: non-finite pose")]
    NonFinitePose {
        /// The vertex.
        id: VertexId,
    },
    /// An operation referenced a vertex that is not in the graph.
    #[error("unknown vertex {id} (referenced by {context})")]
    UnknownVertex {
        /// The missing id.
        id: VertexId,
        /// What referenced it, e.g. "edge 3 -> 7".
        context: String,
    },
    /// An edge from a vertex to itself carries no information about the poses.
    #[error("edge {id} -> {id} connects a vertex to itself")]
    SelfLoop {
        /// The vertex.
        id: VertexId,
    },
    /// An edge measurement contained NaN or ±∞.
    #[error("edge {} -> {}: non-finite measurement", edge.0, edge.1)]
    NonFiniteMeasurement {
        /// `(from, to)`.
        edge: (VertexId, VertexId),
    },
    /// An information matrix contained NaN or ±∞.
    #[error("edge {} -> {}: non-finite information matrix", edge.0, edge.1)]
    NonFiniteInformation {
        /// `(from, to)`.
        edge: (VertexId, VertexId),
    },
    /// An information matrix was not symmetric.
    #[error("edge {} -> {}: information matrix not symmetric (max |Ω − Ωᵀ| = {asymmetry:e})", edge.0, edge.1)]
    InformationNotSymmetric {
        /// `(from, to)`.
        edge: (VertexId, VertexId),
        /// The largest asymmetry.
        asymmetry: f64,
    },
    /// An information matrix had a negative eigenvalue.
    #[error(
        "edge {} -> {}: information matrix not positive semidefinite (min eigenvalue {min_eigenvalue:e})",
        edge.0,
        edge.1
    )]
    InformationNotPositiveSemidefinite {
        /// `(from, to)`.
        edge: (VertexId, VertexId),
        /// The smallest eigenvalue.
        min_eigenvalue: f64,
    },
    /// Vertices that no chain of edges connects to a vertex with a pose.
    #[error("{count} vertices (e.g. {example}) are not connected to any vertex with a pose")]
    Disconnected {
        /// How many vertices could not be reached.
        count: usize,
        /// One of them.
        example: VertexId,
    },
    /// The normal equations could not be factorized: some direction of the free poses is not
    /// constrained by any edge (a vertex without edges, or a subgraph not linked to the
    /// fixed vertices), or the estimate is numerically degenerate.
    #[error("normal equations not positive definite at iteration {iteration}: {reason}")]
    SingularSystem {
        /// The iteration that failed (0-based).
        iteration: usize,
        /// faer's description of the failure.
        reason: String,
    },
    /// A solver setting out of range.
    #[error("invalid solver parameter {name}: {reason}")]
    InvalidParameter {
        /// Parameter name.
        name: &'static str,
        /// Why it is invalid.
        reason: String,
    },
}

/// An SE(2) pose graph: vertices keyed by id and between-edges in insertion order.
///
/// Every vertex and edge is checked when added, so a graph is always well formed: finite
/// poses, valid information matrices, and edges only between existing vertices.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PoseGraph {
    vertices: BTreeMap<VertexId, Vertex>,
    edges: Vec<BetweenEdge>,
}

impl PoseGraph {
    /// An empty graph.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a free vertex with its initial estimate.
    pub fn add_vertex(&mut self, id: VertexId, world_from_robot: Pose2) -> Result<(), PoseGraphError> {
        if !world_from_robot.is_finite() {
            return Err(PoseGraphError::NonFinitePose { id });
        }
        if self.vertices.contains_key(&id) {
            return Err(PoseGraphError::DuplicateVertex { id });
        }
        self.vertices.insert(id, Vertex { world_from_robot, fixed: false });
        Ok(())
    }

    /// Marks a vertex as fixed (an anchor) or free.
    pub fn set_fixed(&mut self, id: VertexId, fixed: bool) -> Result<(), PoseGraphError> {
        let vertex = self
            .vertices
            .get_mut(&id)
            .ok_or_else(|| PoseGraphError::UnknownVertex { id, context: "set_fixed".into() })?;
        vertex.fixed = fixed;
        Ok(())
    }

    /// Adds an edge after validating it (see [`BetweenEdge::validate`]) and checking that both
    /// vertices exist.
    pub fn add_edge(&mut self, edge: BetweenEdge) -> Result<(), PoseGraphError> {
        edge.validate()?;
        for id in [edge.from, edge.to] {
            if !self.vertices.contains_key(&id) {
                return Err(PoseGraphError::UnknownVertex {
                    id,
                    context: format!("edge {} -> {}", edge.from, edge.to),
                });
            }
        }
        self.edges.push(edge);
        Ok(())
    }

    /// The vertices, in increasing id order.
    pub fn vertices(&self) -> &BTreeMap<VertexId, Vertex> {
        &self.vertices
    }

    /// The edges, in insertion order.
    pub fn edges(&self) -> &[BetweenEdge] {
        &self.edges
    }

    /// The current estimate of a vertex.
    pub fn pose(&self, id: VertexId) -> Option<Pose2> {
        self.vertices.get(&id).map(|v| v.world_from_robot)
    }

    /// Replaces the estimate of an existing vertex.
    pub fn set_pose(&mut self, id: VertexId, world_from_robot: Pose2) -> Result<(), PoseGraphError> {
        if !world_from_robot.is_finite() {
            return Err(PoseGraphError::NonFinitePose { id });
        }
        let vertex = self
            .vertices
            .get_mut(&id)
            .ok_or_else(|| PoseGraphError::UnknownVertex { id, context: "set_pose".into() })?;
        vertex.world_from_robot = world_from_robot;
        Ok(())
    }

    /// The total cost `χ² = Σ e_ijᵀ Ω_ij e_ij` at the current estimate.
    pub fn chi2(&self) -> f64 {
        self.edges
            .iter()
            .map(|edge| {
                edge_chi2(
                    edge,
                    &self.vertices[&edge.from].world_from_robot,
                    &self.vertices[&edge.to].world_from_robot,
                )
            })
            .sum()
    }

    /// The ids the optimizer holds fixed: the flagged ones, or the smallest id if none is.
    pub fn gauge_vertices(&self) -> Vec<VertexId> {
        let flagged: Vec<VertexId> =
            self.vertices.iter().filter(|(_, v)| v.fixed).map(|(&id, _)| id).collect();
        if flagged.is_empty() { self.vertices.keys().next().copied().into_iter().collect() } else { flagged }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn edge(from: VertexId, to: VertexId, information: Matrix3<f64>) -> BetweenEdge {
        BetweenEdge { from, to, from_from_to: Pose2::new(1.0, 0.0, 0.0), information }
    }

    fn two_vertices() -> PoseGraph {
        let mut graph = PoseGraph::new();
        graph.add_vertex(0, Pose2::identity()).unwrap();
        graph.add_vertex(1, Pose2::new(1.0, 0.0, 0.0)).unwrap();
        graph
    }

    #[test]
    fn rejects_bad_vertices() {
        let mut graph = two_vertices();
        assert_eq!(graph.add_vertex(1, Pose2::identity()), Err(PoseGraphError::DuplicateVertex { id: 1 }));
        let nan = Pose2 { x: f64::NAN, y: 0.0, theta: 0.0 };
        assert_eq!(graph.add_vertex(2, nan), Err(PoseGraphError::NonFinitePose { id: 2 }));
        assert!(matches!(graph.set_fixed(9, true), Err(PoseGraphError::UnknownVertex { id: 9, .. })));
    }

    #[test]
    fn rejects_bad_edges() {
        let mut graph = two_vertices();
        let eye = Matrix3::identity();
        assert!(matches!(graph.add_edge(edge(0, 5, eye)), Err(PoseGraphError::UnknownVertex { id: 5, .. })));
        assert_eq!(graph.add_edge(edge(1, 1, eye)), Err(PoseGraphError::SelfLoop { id: 1 }));
        let mut asymmetric = eye;
        asymmetric[(0, 1)] = 0.5;
        assert!(matches!(
            graph.add_edge(edge(0, 1, asymmetric)),
            Err(PoseGraphError::InformationNotSymmetric { edge: (0, 1), .. })
        ));
        let indefinite = Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, -0.1, 1.0));
        assert!(matches!(
            graph.add_edge(edge(0, 1, indefinite)),
            Err(PoseGraphError::InformationNotPositiveSemidefinite { edge: (0, 1), .. })
        ));
        let mut inf = eye;
        inf[(2, 2)] = f64::INFINITY;
        assert_eq!(
            graph.add_edge(edge(0, 1, inf)),
            Err(PoseGraphError::NonFiniteInformation { edge: (0, 1) })
        );
        let mut bad_z = edge(0, 1, eye);
        bad_z.from_from_to.theta = f64::NAN;
        assert_eq!(graph.add_edge(bad_z), Err(PoseGraphError::NonFiniteMeasurement { edge: (0, 1) }));
        assert!(graph.edges().is_empty(), "rejected edges must not be added");
        // A singular (rank-deficient) but semidefinite information is accepted.
        let singular = Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, 0.0, 1.0));
        graph.add_edge(edge(0, 1, singular)).unwrap();
    }

    #[test]
    fn gauge_defaults_to_smallest_id() {
        let mut graph = PoseGraph::new();
        graph.add_vertex(7, Pose2::identity()).unwrap();
        graph.add_vertex(3, Pose2::identity()).unwrap();
        assert_eq!(graph.gauge_vertices(), vec![3]);
        graph.set_fixed(7, true).unwrap();
        assert_eq!(graph.gauge_vertices(), vec![7]);
    }

    #[test]
    fn chi2_sums_weighted_squared_errors() {
        let mut graph = two_vertices();
        let information = Matrix3::from_diagonal(&nalgebra::Vector3::new(4.0, 9.0, 16.0));
        // Measured 1 m ahead, estimate 1 m ahead: zero; then move vertex 1 to (1.5, 0.2, 0.1).
        graph.add_edge(edge(0, 1, information)).unwrap();
        assert_eq!(graph.chi2(), 0.0);
        graph.set_pose(1, Pose2::new(1.5, 0.2, 0.1)).unwrap();
        let expected = 4.0 * 0.5f64.powi(2) + 9.0 * 0.2f64.powi(2) + 16.0 * 0.1f64.powi(2);
        assert!((graph.chi2() - expected).abs() < 1e-12, "{} vs {expected}", graph.chi2());
    }
}
