//! Views and exports of one [`MapVersion`], sans-IO: the landmarks in a bounding box, the
//! landmarks as GeoJSON, and the robots' frames and alignment constraints as a g2o pose
//! graph. The HTTP handlers only call these and send the bytes.
//!
//! # GeoJSON (`/api/v1/export/landmarks.geojson`)
//! RFC 7946: a `FeatureCollection` with one `Point` feature per landmark of the world-frame
//! map (unaligned robots' layers are in other frames and left out), `id` the landmark's map id,
//! and properties `robot` (the robot whose own landmark it is, from its `"<robot>/…"` id;
//! `null` for a landmark fused from shared global ids), `covariance` (`[xx, xy, yy]`, m²) and,
//! in `Estimate` mode, `members`. Coordinates are `[x, y]` in metres of the world frame, not
//! WGS 84 longitude/latitude: RFC 7946 §4 allows another reference system by prior
//! arrangement between the parties, and this document is that arrangement. The map version
//! is the foreign member `fleetmap_version`.
//!
//! # g2o (`/api/v1/export/graph.g2o`)
//! One `VERTEX_SE2` per robot at its `world_from_robot` (identity in `Known` mode and while
//! unaligned), vertex ids `0..n` in robot-id order (named in `#` comment lines, which g2o
//! readers skip); the anchor (every robot in `Known` mode, whose frames *are* the world frame)
//! is `FIX`ed. Each aligned robot with a reference gets an `EDGE_SE2` from its reference:
//! the measurement `reference_from_robot = world_from_reference⁻¹ ∘ world_from_robot`, the
//! information the inverse of the robot's served `world_from_robot` covariance — conservative,
//! since that covariance also carries the reference's own uncertainty. An aligned robot whose
//! covariance is not invertible gets no edge (a comment line says so). Written by
//! `fleetmap_slam::posegraph::write_g2o`, so the file parses back with `parse_g2o`.

use fleetmap_slam::geometry::Pose2;
use fleetmap_slam::posegraph::{BetweenEdge, PoseGraph, write_g2o};
use serde::Serialize;

use crate::alignment::StartPoseMode;
use crate::map::{AlignmentView, LandmarkView, MapVersion, PoseView};
use crate::query::BoundingBox;

/// Most landmarks in one `GET /api/v1/landmarks` response; more matches set `truncated`.
pub const MAX_LANDMARKS_PER_RESPONSE: usize = 10_000;

/// The body of `GET /api/v1/landmarks`.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct LandmarksInBox<'a> {
    /// The map version the landmarks belong to.
    pub version: u64,
    /// The box asked for, `[x0, y0, x1, y1]` (`null` for the whole map).
    pub bbox: Option<[f64; 4]>,
    /// The landmarks whose mean lies in the box (border included), in map order, at most
    /// [`MAX_LANDMARKS_PER_RESPONSE`].
    #[schema(value_type = Vec<LandmarkView>)]
    pub landmarks: Vec<&'a LandmarkView>,
    /// Whether more landmarks matched than were returned.
    pub truncated: bool,
}

/// The world-frame landmarks of `version` inside `bbox` (all without one).
pub fn landmarks_in_box(version: &MapVersion, bbox: Option<BoundingBox>) -> LandmarksInBox<'_> {
    let mut matching = version.view.landmarks.iter().filter(|l| bbox.is_none_or(|b| b.contains(l.x, l.y)));
    let landmarks: Vec<&LandmarkView> = matching.by_ref().take(MAX_LANDMARKS_PER_RESPONSE).collect();
    let truncated = matching.next().is_some();
    LandmarksInBox {
        version: version.version,
        bbox: bbox.map(|b| [b.x0, b.y0, b.x1, b.y1]),
        landmarks,
        truncated,
    }
}

/// The robot a landmark id names (`"r2/5"`, `"r2/g5"` → `r2`), `None` for a shared global id.
pub fn owning_robot(landmark_id: &str) -> Option<&str> {
    landmark_id.split_once('/').map(|(robot, _)| robot)
}

#[derive(Serialize)]
struct FeatureCollection<'a> {
    r#type: &'static str,
    fleetmap_version: u64,
    features: Vec<Feature<'a>>,
}

#[derive(Serialize)]
struct Feature<'a> {
    r#type: &'static str,
    id: &'a str,
    geometry: Point,
    properties: Properties<'a>,
}

#[derive(Serialize)]
struct Point {
    r#type: &'static str,
    coordinates: [f64; 2],
}

#[derive(Serialize)]
struct Properties<'a> {
    robot: Option<&'a str>,
    covariance: [f64; 3],
    #[serde(skip_serializing_if = "<[String]>::is_empty")]
    members: &'a [String],
}

/// The GeoJSON document of `version`'s world-frame landmarks (see the [module docs](self)).
pub fn landmarks_geojson(version: &MapVersion) -> Vec<u8> {
    let features = version
        .view
        .landmarks
        .iter()
        .map(|l| Feature {
            r#type: "Feature",
            id: &l.id,
            geometry: Point { r#type: "Point", coordinates: [l.x, l.y] },
            properties: Properties { robot: owning_robot(&l.id), covariance: l.cov, members: &l.members },
        })
        .collect();
    let collection =
        FeatureCollection { r#type: "FeatureCollection", fleetmap_version: version.version, features };
    // Strings and floats only; serde_json writes non-finite floats as null.
    serde_json::to_vec(&collection).expect("GeoJSON serializes")
}

fn pose(p: &PoseView) -> Pose2 {
    Pose2::new(p.x_m, p.y_m, p.theta_rad)
}

/// The g2o text of the robots' frames and alignment constraints (see the [module docs](self)).
pub fn alignment_g2o(alignment: &AlignmentView) -> String {
    let known = alignment.mode == StartPoseMode::Known;
    let mut graph = PoseGraph::new();
    let mut comments =
        format!("# fleetmap map version {}: robot frames world_from_robot\n", alignment.version);
    let vertex_of = |id: &str| alignment.robots.iter().position(|r| r.id == id).map(|i| i as u64);
    for (vertex, robot) in (0u64..).zip(&alignment.robots) {
        comments.push_str(&format!("# vertex {vertex} = robot {}\n", robot.id));
        graph
            .add_vertex(vertex, pose(&robot.world_from_robot))
            .expect("served transforms are finite and ids unique");
        if known || robot.anchor {
            graph.set_fixed(vertex, true).expect("the vertex was just added");
        }
    }
    for (vertex, robot) in (0u64..).zip(&alignment.robots) {
        let Some(reference) = robot.reference.as_deref().filter(|_| robot.aligned && !robot.anchor) else {
            continue;
        };
        let (Some(from), Some(reference_view)) =
            (vertex_of(reference), alignment.robots.iter().find(|r| r.id == reference))
        else {
            continue;
        };
        let covariance = nalgebra::Matrix3::from_fn(|i, j| robot.covariance[i][j]);
        let information = covariance.try_inverse().map(|i| 0.5 * (i + i.transpose()));
        let edge = information.map(|information| BetweenEdge {
            from,
            to: vertex,
            from_from_to: pose(&reference_view.world_from_robot).between(&pose(&robot.world_from_robot)),
            information,
        });
        match edge.map(|e| graph.add_edge(e)) {
            Some(Ok(())) => {}
            _ => comments.push_str(&format!(
                "# robot {} is aligned to {reference}, but its covariance is not a valid information: no edge\n",
                robot.id
            )),
        }
    }
    write_g2o(&graph, &mut comments).expect("writing to a String cannot fail");
    comments
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;
    use std::sync::Arc;

    use fleetmap_slam::posegraph::parse_g2o;

    use super::*;
    use crate::core::CoreStats;
    use crate::map::{EvidenceView, KindCounts, MapView, RobotAlignmentView};

    fn landmark(id: &str, x: f64, y: f64) -> LandmarkView {
        LandmarkView { id: id.into(), x, y, cov: [0.1, 0.0, 0.2], members: Vec::new() }
    }

    fn version(landmarks: Vec<LandmarkView>) -> MapVersion {
        let view = MapView { version: 3, frame: "world", landmarks, layers: Vec::new(), robots: Vec::new() };
        let alignment =
            AlignmentView { version: 3, mode: StartPoseMode::Known, anchor: None, robots: Vec::new() };
        MapVersion::new(1, view, HashMap::new(), CoreStats::default(), Arc::default(), alignment, 0.0)
    }

    #[test]
    fn bbox_keeps_border_and_caps_the_count() {
        let v = version(vec![landmark("1", 0.0, 0.0), landmark("r2/5", 2.0, 1.0), landmark("3", 2.5, 1.0)]);
        let b = BoundingBox { x0: 0.0, y0: 0.0, x1: 2.0, y1: 1.0 };
        let ids: Vec<&str> = landmarks_in_box(&v, Some(b)).landmarks.iter().map(|l| l.id.as_str()).collect();
        assert_eq!(ids, ["1", "r2/5"]);
        assert_eq!(landmarks_in_box(&v, None).landmarks.len(), 3);

        let many = (0..MAX_LANDMARKS_PER_RESPONSE + 1).map(|i| landmark(&i.to_string(), 0.0, 0.0)).collect();
        let v = version(many);
        let r = landmarks_in_box(&v, None);
        assert_eq!((r.landmarks.len(), r.truncated), (MAX_LANDMARKS_PER_RESPONSE, true));
    }

    #[test]
    fn geojson_points_with_properties() {
        let mut merged = landmark("r1/g4", 1.0, -2.0);
        merged.members = vec!["r1/g4".into(), "r2/g9".into()];
        let v = version(vec![landmark("17", 0.5, 1.5), merged]);
        let doc: serde_json::Value = serde_json::from_slice(&landmarks_geojson(&v)).unwrap();
        assert_eq!(doc["type"], "FeatureCollection");
        assert_eq!(doc["fleetmap_version"], 3);
        assert_eq!(
            doc["features"][0],
            serde_json::json!({"type": "Feature", "id": "17",
                "geometry": {"type": "Point", "coordinates": [0.5, 1.5]},
                "properties": {"robot": null, "covariance": [0.1, 0.0, 0.2]}})
        );
        assert_eq!(doc["features"][1]["properties"]["robot"], "r1");
        assert_eq!(doc["features"][1]["properties"]["members"], serde_json::json!(["r1/g4", "r2/g9"]));
        assert_eq!(doc["features"][1]["geometry"]["coordinates"], serde_json::json!([1.0, -2.0]));
    }

    fn robot(
        id: &str,
        pose: [f64; 3],
        aligned: bool,
        anchor: bool,
        reference: Option<&str>,
    ) -> RobotAlignmentView {
        let zero = KindCounts { landmarks: 0, grid: 0, sighting: 0 };
        let sigma2 = if anchor || !aligned { 0.0 } else { 0.04 };
        RobotAlignmentView {
            id: id.into(),
            aligned,
            anchor,
            world_from_robot: PoseView { x_m: pose[0], y_m: pose[1], theta_rad: pose[2] },
            covariance: [[sigma2, 0.0, 0.0], [0.0, sigma2, 0.0], [0.0, 0.0, sigma2 / 4.0]],
            evidence: EvidenceView { accepted: zero, rejected: zero },
            last_changed_s: None,
            reference: reference.map(str::to_owned),
            candidates: 0,
            attempts: 0,
            refusals: 0,
            grid_alignment: Default::default(),
        }
    }

    #[test]
    fn g2o_has_frames_fixed_anchor_and_alignment_edges() {
        let alignment = AlignmentView {
            version: 9,
            mode: StartPoseMode::Estimate,
            anchor: Some("a".into()),
            robots: vec![
                robot("a", [0.0, 0.0, 0.0], true, true, None),
                robot("b", [2.0, 1.0, std::f64::consts::FRAC_PI_2], true, false, Some("a")),
                robot("c", [0.0, 0.0, 0.0], false, false, None),
            ],
        };
        let text = alignment_g2o(&alignment);
        assert!(text.contains("# vertex 1 = robot b\n"), "{text}");
        let doc = parse_g2o(&text).unwrap();
        assert_eq!(doc.vertices.len(), 3);
        assert_eq!(doc.fixed, [0]);
        assert_eq!(doc.edges.len(), 1);
        let edge = &doc.edges[0];
        assert_eq!((edge.from, edge.to), (0, 1));
        let z = edge.from_from_to;
        assert!((z.x - 2.0).abs() < 1e-12 && (z.y - 1.0).abs() < 1e-12, "{z:?}");
        assert!((edge.information[(0, 0)] - 25.0).abs() < 1e-9);
        assert!((edge.information[(2, 2)] - 100.0).abs() < 1e-9);

        let known = AlignmentView {
            version: 1,
            mode: StartPoseMode::Known,
            anchor: None,
            robots: vec![robot("a", [0.0; 3], true, false, None), robot("b", [0.0; 3], true, false, None)],
        };
        let doc = parse_g2o(&alignment_g2o(&known)).unwrap();
        assert_eq!((doc.vertices.len(), doc.fixed.len(), doc.edges.len()), (2, 2, 0));
    }

    #[test]
    fn singular_covariance_gets_a_comment_not_an_edge() {
        let mut b = robot("b", [1.0, 0.0, 0.0], true, false, Some("a"));
        b.covariance = [[0.0; 3]; 3];
        let alignment = AlignmentView {
            version: 2,
            mode: StartPoseMode::Estimate,
            anchor: Some("a".into()),
            robots: vec![robot("a", [0.0; 3], true, true, None), b],
        };
        let text = alignment_g2o(&alignment);
        assert!(text.contains("# robot b is aligned to a"), "{text}");
        assert!(parse_g2o(&text).unwrap().edges.is_empty());
    }
}
