//! The g2o 2D text format (Kümmerle et al., "g2o: A general framework for graph
//! optimization", ICRA 2011; the format of the standard pose-graph benchmarks):
//!
//! ```text
//! VERTEX_SE2 id x y θ
//! EDGE_SE2 i j dx dy dθ I11 I12 I13 I22 I23 I33
//! FIX id [id …]
//! ```
//!
//! An edge's `(dx, dy, dθ)` is pose `j` in the frame of pose `i`, and the six numbers after it
//! are the upper triangle, row by row, of its **information** matrix. Blank lines and lines
//! starting with `#` are skipped; any other tag (e.g. the 3D `VERTEX_SE3:QUAT`) is an error
//! naming its line, as is a malformed or non-finite number, naming the field and its token.
//!
//! Vertices that edges mention without a `VERTEX_SE2` line (CSAIL, manhattan) are placed by
//! [`initialize_by_odometry_chain`](super::initialize_by_odometry_chain) when the document
//! becomes a [`PoseGraph`].
//!
//! Numbers are written with Rust's shortest round-trip formatting (`{:?}` of `f64`: the
//! fewest digits that parse back to the same bits, with an exponent only for very large or
//! small magnitudes), so writing and reading again reproduces every value exactly.

use super::{BetweenEdge, PoseGraph, PoseGraphError, VertexId, initialize_by_odometry_chain};
use crate::geometry::{Pose2, wrap_angle};
use nalgebra::Matrix3;
use std::collections::{BTreeMap, BTreeSet};
use std::f64::consts::PI;
use std::fmt::Write;
use std::io::BufRead;
use thiserror::Error;

const VERTEX_FIELDS: [&str; 4] = ["id", "x", "y", "theta"];
const EDGE_FIELDS: [&str; 11] =
    ["from", "to", "dx", "dy", "dtheta", "I11", "I12", "I13", "I22", "I23", "I33"];

/// A g2o document that could not be read. Line numbers start at 1.
#[derive(Debug, Error)]
pub enum G2oError {
    /// A tag this reader does not know (3D types, landmarks, parameters, …).
    #[error("line {line}: unknown tag `{tag}` (supported: VERTEX_SE2, EDGE_SE2, FIX)")]
    UnknownTag {
        /// The line.
        line: usize,
        /// The first token of the line.
        tag: String,
    },
    /// A line with too few or too many values for its tag.
    #[error("line {line}: {tag} takes {expected} values, found {found}")]
    WrongValueCount {
        /// The line.
        line: usize,
        /// The tag.
        tag: &'static str,
        /// How many values the tag takes (`1..` for FIX: at least one).
        expected: &'static str,
        /// How many the line has.
        found: usize,
    },
    /// A token that is not the number its field needs.
    #[error("line {line}: {field} = `{token}` is not a {kind}")]
    InvalidNumber {
        /// The line.
        line: usize,
        /// The field, e.g. `dtheta` or `I22`.
        field: &'static str,
        /// The offending token.
        token: String,
        /// What was expected: "vertex id (non-negative integer)" or "finite number".
        kind: &'static str,
    },
    /// A well-formed line whose vertex or edge is invalid (duplicate vertex, self loop,
    /// information matrix not positive semidefinite, …).
    #[error("line {line}: {source}")]
    InvalidElement {
        /// The line.
        line: usize,
        /// What is wrong with it.
        #[source]
        source: PoseGraphError,
    },
    /// A `FIX` of a vertex that no `VERTEX_SE2` or `EDGE_SE2` line mentions.
    #[error("line {line}: FIX of vertex {id}, which no VERTEX_SE2 or EDGE_SE2 line mentions")]
    UnknownFixedVertex {
        /// The line of the FIX.
        line: usize,
        /// The vertex.
        id: VertexId,
    },
    /// Reading the input failed.
    #[error("line {line}: read failed: {source}")]
    Io {
        /// The line that could not be read.
        line: usize,
        /// The reader's error.
        #[source]
        source: std::io::Error,
    },
    /// The document is well formed but cannot become a pose graph (vertices not connected to
    /// any vertex with a pose).
    #[error("{0}")]
    Graph(#[from] PoseGraphError),
}

/// The contents of a g2o 2D document, checked line by line.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct G2oDocument {
    /// `VERTEX_SE2` lines, in file order.
    pub vertices: Vec<(VertexId, Pose2)>,
    /// `EDGE_SE2` lines, in file order; each already passed [`BetweenEdge::validate`].
    pub edges: Vec<BetweenEdge>,
    /// Ids named by `FIX` lines, in file order.
    pub fixed: Vec<VertexId>,
}

impl G2oDocument {
    /// Builds the pose graph: the `VERTEX_SE2` poses, the edges, the fixed flags, and, for
    /// vertices that only edges mention, poses chained along the odometry.
    pub fn into_pose_graph(self) -> Result<PoseGraph, G2oError> {
        let known: BTreeMap<VertexId, Pose2> = self.vertices.iter().copied().collect();
        let poses = initialize_by_odometry_chain(&known, &self.edges)?;
        let mut graph = PoseGraph::new();
        for (id, pose) in poses {
            graph.add_vertex(id, pose)?;
        }
        for id in self.fixed {
            graph.set_fixed(id, true)?;
        }
        for edge in self.edges {
            graph.add_edge(edge)?;
        }
        Ok(graph)
    }
}

/// A pose from file values, keeping θ bit-exact when it is already in `[-π, π)` (wrapping
/// rounds, which would break exact round trips).
fn pose_from_values(x: f64, y: f64, theta: f64) -> Pose2 {
    let theta = if (-PI..PI).contains(&theta) { theta } else { wrap_angle(theta) };
    Pose2 { x, y, theta }
}

struct Parser {
    document: G2oDocument,
    vertex_ids: BTreeSet<VertexId>,
    fix_lines: Vec<(usize, VertexId)>,
}

impl Parser {
    fn new() -> Self {
        Self { document: G2oDocument::default(), vertex_ids: BTreeSet::new(), fix_lines: Vec::new() }
    }

    fn line(&mut self, line: usize, text: &str) -> Result<(), G2oError> {
        let mut tokens = text.split_whitespace();
        let Some(tag) = tokens.next() else { return Ok(()) };
        if tag.starts_with('#') {
            return Ok(());
        }
        let values: Vec<&str> = tokens.collect();
        let id = |field: &'static str, token: &str| {
            token.parse::<VertexId>().map_err(|_| G2oError::InvalidNumber {
                line,
                field,
                token: token.to_owned(),
                kind: "vertex id (non-negative integer)",
            })
        };
        let number = |field: &'static str, token: &str| match token.parse::<f64>() {
            Ok(value) if value.is_finite() => Ok(value),
            _ => Err(G2oError::InvalidNumber { line, field, token: token.to_owned(), kind: "finite number" }),
        };
        let count = |tag: &'static str, expected: &'static str, ok: bool| {
            if ok {
                Ok(())
            } else {
                Err(G2oError::WrongValueCount { line, tag, expected, found: values.len() })
            }
        };
        match tag {
            "VERTEX_SE2" => {
                count("VERTEX_SE2", "4", values.len() == VERTEX_FIELDS.len())?;
                let vertex = id(VERTEX_FIELDS[0], values[0])?;
                let mut xyt = [0.0; 3];
                for (k, slot) in xyt.iter_mut().enumerate() {
                    *slot = number(VERTEX_FIELDS[k + 1], values[k + 1])?;
                }
                if !self.vertex_ids.insert(vertex) {
                    return Err(G2oError::InvalidElement {
                        line,
                        source: PoseGraphError::DuplicateVertex { id: vertex },
                    });
                }
                self.document.vertices.push((vertex, pose_from_values(xyt[0], xyt[1], xyt[2])));
            }
            "EDGE_SE2" => {
                count("EDGE_SE2", "11", values.len() == EDGE_FIELDS.len())?;
                let from = id(EDGE_FIELDS[0], values[0])?;
                let to = id(EDGE_FIELDS[1], values[1])?;
                let mut v = [0.0; 9];
                for (k, slot) in v.iter_mut().enumerate() {
                    *slot = number(EDGE_FIELDS[k + 2], values[k + 2])?;
                }
                let [dx, dy, dtheta, i11, i12, i13, i22, i23, i33] = v;
                #[rustfmt::skip]
                let information = Matrix3::new(
                    i11, i12, i13,
                    i12, i22, i23,
                    i13, i23, i33,
                );
                let edge =
                    BetweenEdge { from, to, from_from_to: pose_from_values(dx, dy, dtheta), information };
                edge.validate().map_err(|source| G2oError::InvalidElement { line, source })?;
                self.document.edges.push(edge);
            }
            "FIX" => {
                count("FIX", "1..", !values.is_empty())?;
                for token in values {
                    let vertex = id("id", token)?;
                    self.fix_lines.push((line, vertex));
                    self.document.fixed.push(vertex);
                }
            }
            other => return Err(G2oError::UnknownTag { line, tag: other.to_owned() }),
        }
        Ok(())
    }

    fn finish(mut self) -> Result<G2oDocument, G2oError> {
        // FIX may come before the lines that define its vertex, so it is checked at the end.
        self.vertex_ids.extend(self.document.edges.iter().flat_map(|e| [e.from, e.to]));
        if let Some(&(line, id)) = self.fix_lines.iter().find(|(_, id)| !self.vertex_ids.contains(id)) {
            return Err(G2oError::UnknownFixedVertex { line, id });
        }
        Ok(self.document)
    }
}

/// Parses a g2o 2D document from a string.
pub fn parse_g2o(text: &str) -> Result<G2oDocument, G2oError> {
    let mut parser = Parser::new();
    for (index, line) in text.lines().enumerate() {
        parser.line(index + 1, line)?;
    }
    parser.finish()
}

/// Parses a g2o 2D document from a reader, line by line.
pub fn read_g2o(reader: impl BufRead) -> Result<G2oDocument, G2oError> {
    let mut parser = Parser::new();
    for (index, line) in reader.lines().enumerate() {
        let line_text = line.map_err(|source| G2oError::Io { line: index + 1, source })?;
        parser.line(index + 1, &line_text)?;
    }
    parser.finish()
}

/// Parses a g2o 2D document and builds its pose graph ([`G2oDocument::into_pose_graph`]).
pub fn pose_graph_from_g2o(text: &str) -> Result<PoseGraph, G2oError> {
    parse_g2o(text)?.into_pose_graph()
}

/// Writes `graph` as g2o 2D text: vertices in id order, `FIX` lines, then edges in order.
pub fn write_g2o(graph: &PoseGraph, out: &mut impl Write) -> std::fmt::Result {
    for (id, vertex) in graph.vertices() {
        let p = vertex.world_from_robot;
        writeln!(out, "VERTEX_SE2 {id} {:?} {:?} {:?}", p.x, p.y, p.theta)?;
    }
    for (id, _) in graph.vertices().iter().filter(|(_, v)| v.fixed) {
        writeln!(out, "FIX {id}")?;
    }
    for edge in graph.edges() {
        let z = edge.from_from_to;
        let i = &edge.information;
        writeln!(
            out,
            "EDGE_SE2 {} {} {:?} {:?} {:?} {:?} {:?} {:?} {:?} {:?} {:?}",
            edge.from,
            edge.to,
            z.x,
            z.y,
            z.theta,
            i[(0, 0)],
            i[(0, 1)],
            i[(0, 2)],
            i[(1, 1)],
            i[(1, 2)],
            i[(2, 2)]
        )?;
    }
    Ok(())
}

/// [`write_g2o`] into a new string.
pub fn to_g2o_string(graph: &PoseGraph) -> String {
    let mut text = String::new();
    write_g2o(graph, &mut text).expect("writing to a String cannot fail");
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    const SMALL: &str = "\
# a comment
VERTEX_SE2 0 0 0 0
VERTEX_SE2 1 1.0 0.0 0.1

EDGE_SE2 0 1 1.0 0.0 0.1 100 0 0 100 0 1000
FIX 0
";

    #[test]
    fn parses_vertices_edges_and_fix() {
        let doc = parse_g2o(SMALL).unwrap();
        assert_eq!(doc.vertices, vec![(0, Pose2::identity()), (1, Pose2 { x: 1.0, y: 0.0, theta: 0.1 })]);
        assert_eq!(doc.fixed, vec![0]);
        assert_eq!(doc.edges.len(), 1);
        assert_eq!(
            doc.edges[0].information,
            Matrix3::from_diagonal(&nalgebra::Vector3::new(100.0, 100.0, 1000.0))
        );
        let graph = doc.into_pose_graph().unwrap();
        assert!(graph.vertices()[&0].fixed && !graph.vertices()[&1].fixed);
        let from_reader = read_g2o(std::io::Cursor::new(SMALL)).unwrap();
        assert_eq!(from_reader, parse_g2o(SMALL).unwrap());
    }

    #[test]
    fn off_diagonal_information_fills_both_triangles() {
        let doc = parse_g2o("EDGE_SE2 0 1 1 0 0 10 1 2 20 3 30").unwrap();
        let i = doc.edges[0].information;
        assert_eq!(
            (i[(0, 1)], i[(1, 0)], i[(0, 2)], i[(2, 0)], i[(1, 2)], i[(2, 1)]),
            (1.0, 1.0, 2.0, 2.0, 3.0, 3.0)
        );
        assert_eq!((i[(0, 0)], i[(1, 1)], i[(2, 2)]), (10.0, 20.0, 30.0));
    }

    fn error_of(text: &str) -> String {
        parse_g2o(text).unwrap_err().to_string()
    }

    #[test]
    fn errors_name_the_line_and_token() {
        assert_eq!(
            error_of("VERTEX_SE2 0 0 0 0\nVERTEX_SE3:QUAT 1 0 0 0 0 0 0 1\n"),
            "line 2: unknown tag `VERTEX_SE3:QUAT` (supported: VERTEX_SE2, EDGE_SE2, FIX)"
        );
        assert_eq!(error_of("\n\nVERTEX_SE2 0 0 0\n"), "line 3: VERTEX_SE2 takes 4 values, found 3");
        assert_eq!(
            error_of("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 1 1 0 0x1 1 0 0 1 0 1\n"),
            "line 2: dtheta = `0x1` is not a finite number"
        );
        assert_eq!(
            error_of("VERTEX_SE2 -3 0 0 0"),
            "line 1: id = `-3` is not a vertex id (non-negative integer)"
        );
        assert_eq!(
            error_of("EDGE_SE2 0 1 1 0 0 1 0 0 nan 0 1"),
            "line 1: I22 = `nan` is not a finite number"
        );
        assert!(
            error_of("EDGE_SE2 0 1 1 0 0 1 0 0 -1 0 1")
                .starts_with("line 1: edge 0 -> 1: information matrix not positive semidefinite")
        );
        assert_eq!(error_of("VERTEX_SE2 4 0 0 0\nVERTEX_SE2 4 1 0 0"), "line 2: vertex 4 already exists");
        assert_eq!(
            error_of("VERTEX_SE2 4 0 0 0\nFIX 4 5"),
            "line 2: FIX of vertex 5, which no VERTEX_SE2 or EDGE_SE2 line mentions"
        );
        assert_eq!(error_of("FIX"), "line 1: FIX takes 1.. values, found 0");
    }

    #[test]
    fn edges_without_vertices_are_chained() {
        let graph =
            pose_graph_from_g2o("EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\nEDGE_SE2 1 2 1 0 0 1 0 0 1 0 1\n").unwrap();
        assert_eq!(graph.pose(2), Some(Pose2::new(2.0, 0.0, 0.0)));
    }

    #[test]
    fn out_of_range_angles_are_wrapped() {
        let doc = parse_g2o("VERTEX_SE2 0 0 0 3.5").unwrap();
        assert!((doc.vertices[0].1.theta - (3.5 - 2.0 * PI)).abs() < 1e-15);
    }
}
