//! Shared test fixtures: realistic messages from real agent cores on the simulator.
#![allow(dead_code, missing_docs)]

use fleetmap_agent::FilterKind;
use fleetmap_agent::core::{AgentConfig, AgentCore, information_entry};
use fleetmap_agent::filters::{build_estimator, params_for_scenario};
use fleetmap_proto as proto;
use fleetmap_server::core::FusedEstimate;
use fleetmap_sim::Simulation;

/// One message as received: the key's robot id and the payload.
#[derive(Debug, Clone, PartialEq)]
pub struct Msg {
    pub robot: String,
    pub bytes: Vec<u8>,
}

/// `robots` agent cores (EKF, known ids) on one simulation of `fleet_4_200`.
pub struct Fleet {
    pub sim: Simulation,
    pub cores: Vec<AgentCore>,
}

impl Fleet {
    pub fn new(robots: usize, duration_s: f64) -> Self {
        let mut scenario = fleetmap_sim::scenarios::load("fleet_4_200").unwrap();
        scenario.robots.count = Some(robots);
        scenario.duration_s = duration_s;
        let sim = Simulation::new(&scenario, scenario.seed).unwrap();
        let cores = (0..robots)
            .map(|i| {
                let params = params_for_scenario(&sim, i).unwrap();
                let config = AgentConfig {
                    robot_id: sim.robot_name(i).unwrap().to_owned(),
                    epoch: 1,
                    ..AgentConfig::default()
                };
                AgentCore::new(config, build_estimator(FilterKind::Ekf, &params).unwrap()).unwrap()
            })
            .collect();
        Self { sim, cores }
    }

    /// Runs the simulation to its end; returns every message in publication order.
    pub fn run(&mut self) -> Vec<Msg> {
        let mut out = Vec::new();
        while let Some(step) = self.sim.step() {
            for (robot, core) in step.robots.iter().zip(&mut self.cores) {
                core.handle_control(step.t_s, &robot.measured_control, robot.dt_s).unwrap();
                if !robot.observations.is_empty() {
                    core.handle_observations(step.t_s, &robot.observations).unwrap();
                }
                if let Some(envelope) = core.poll_outbound(step.t_s) {
                    out.push(msg(&envelope));
                }
            }
        }
        out
    }

    /// Messages that carry every landmark's final state (the round robin passes over every
    /// landmark once).
    pub fn flush(&mut self) -> Vec<Msg> {
        let t_s = self.sim.t_s();
        let mut out = Vec::new();
        for core in &mut self.cores {
            let n = core.estimator().landmark_count().div_ceil(core.config().anti_entropy_entries) + 1;
            for _ in 0..n {
                out.push(msg(&core.build_message(t_s)));
            }
        }
        out
    }

    /// One anti-entropy message per robot.
    pub fn heartbeat(&mut self) -> Vec<Msg> {
        let t_s = self.sim.t_s();
        self.cores.iter_mut().map(|core| msg(&core.build_message(t_s))).collect()
    }

    /// The fused map computed directly from the agents' final estimators: per landmark, the
    /// sum over robots in id order of their information entries, solved.
    pub fn reference(&self) -> Vec<(u32, FusedEstimate)> {
        let mut cores: Vec<&AgentCore> = self.cores.iter().collect();
        cores.sort_by(|a, b| a.config().robot_id.cmp(&b.config().robot_id));
        let mut ids: Vec<u32> = cores.iter().flat_map(|c| c.estimator().landmark_ids()).collect();
        ids.sort_unstable();
        ids.dedup();
        let mut out = Vec::new();
        for id in ids {
            let (mut info, mut eta, mut n) = ([0.0; 4], [0.0; 2], 0);
            for core in &cores {
                let Some(estimate) = core.estimator().landmark(id) else { continue };
                let entry = information_entry(&estimate, proto::IdScope::Global).unwrap();
                for (sum, v) in info.iter_mut().zip(entry.information) {
                    *sum += v;
                }
                for (sum, v) in eta.iter_mut().zip(entry.information_vector) {
                    *sum += v;
                }
                n += 1;
            }
            if let Some(f) = FusedEstimate::solve(info, eta, n) {
                out.push((id, f));
            }
        }
        out
    }
}

pub fn msg(envelope: &proto::Envelope) -> Msg {
    Msg { robot: envelope.robot_id.clone(), bytes: proto::encode(envelope).unwrap() }
}

/// Bit-level equality of two fused maps.
pub fn assert_bit_identical(a: &[(u32, FusedEstimate)], b: &[(u32, FusedEstimate)]) {
    assert_eq!(a.len(), b.len(), "landmark counts differ");
    for ((ia, fa), (ib, fb)) in a.iter().zip(b) {
        assert_eq!(ia, ib);
        let bits = |f: &FusedEstimate| {
            f.information
                .iter()
                .chain(&f.information_vector)
                .chain(&f.mean_m)
                .chain(&f.cov_m2)
                .map(|v| v.to_bits())
                .collect::<Vec<_>>()
        };
        assert_eq!(bits(fa), bits(fb), "landmark {ia} differs: {fa:?} vs {fb:?}");
        assert_eq!(fa.contributors, fb.contributors, "landmark {ia}");
    }
}

/// A hand-made valid envelope with the given entries.
pub fn envelope(robot: &str, epoch: u64, seq: u64, entries: Vec<proto::LandmarkEntry>) -> proto::Envelope {
    proto::Envelope {
        version: proto::WIRE_VERSION,
        robot_id: robot.to_owned(),
        epoch,
        seq,
        stamp_s: seq as f64 * 0.5,
        body: proto::Body::LandmarkInfo(proto::LandmarkInfo {
            pose: proto::PoseEstimate { pose: [seq as f64, 1.0, 0.1], cov: [0.1, 0.0, 0.0, 0.1, 0.0, 0.01] },
            landmarks_total: entries.len() as u32,
            entries,
        }),
    }
}

/// A global entry with information `diag(w, w)` at `mean`.
pub fn entry(landmark: u32, w: f64, mean: [f64; 2]) -> proto::LandmarkEntry {
    proto::LandmarkEntry {
        landmark,
        scope: proto::IdScope::Global,
        information: [w, 0.0, 0.0, w],
        information_vector: [w * mean[0], w * mean[1]],
    }
}

/// A retraction of global landmark `landmark`.
pub fn retraction(landmark: u32) -> proto::LandmarkEntry {
    proto::LandmarkEntry {
        landmark,
        scope: proto::IdScope::Global,
        information: [0.0; 4],
        information_vector: [0.0; 2],
    }
}

/// A hand-made valid grid envelope at resolution `resolution_mm` with the given tiles.
pub fn grid_envelope(
    robot: &str,
    epoch: u64,
    seq: u64,
    resolution_mm: u16,
    tiles: Vec<proto::TileEntry>,
) -> proto::Envelope {
    proto::Envelope {
        version: proto::WIRE_VERSION,
        robot_id: robot.to_owned(),
        epoch,
        seq,
        stamp_s: seq as f64 * 0.5,
        body: proto::Body::GridTiles(proto::GridTiles {
            pose: proto::PoseEstimate { pose: [seq as f64, 2.0, 0.2], cov: [0.1, 0.0, 0.0, 0.1, 0.0, 0.01] },
            resolution_mm,
            tile_cells: proto::GRID_TILE_CELLS as u16,
            tiles_total: tiles.len() as u32,
            tiles,
        }),
    }
}

/// Tile `(x, y)` at `version` with every cell `q`.
pub fn uniform_tile(x: i32, y: i32, version: u32, q: i8) -> proto::TileEntry {
    proto::TileEntry::from_cells(x, y, version, &[q; proto::GRID_TILE_CELL_COUNT])
}

/// One `GET` through the router (no socket): status, headers and the whole body (at most
/// 16 MiB).
pub async fn get(
    state: &fleetmap_server::AppState,
    uri: &str,
    headers: &[(axum::http::header::HeaderName, &str)],
) -> (axum::http::StatusCode, axum::http::HeaderMap, Vec<u8>) {
    let mut request = axum::http::Request::builder().uri(uri);
    for (name, value) in headers {
        request = request.header(name, *value);
    }
    send(state, request.body(axum::body::Body::empty()).unwrap()).await
}

/// Any request through the router (no socket), answered as by [`get`].
pub async fn send(
    state: &fleetmap_server::AppState,
    request: axum::http::Request<axum::body::Body>,
) -> (axum::http::StatusCode, axum::http::HeaderMap, Vec<u8>) {
    use tower::ServiceExt;
    let response = fleetmap_server::app(state.clone()).oneshot(request).await.unwrap();
    let status = response.status();
    let headers = response.headers().clone();
    let body = axum::body::to_bytes(response.into_body(), 1 << 24).await.unwrap().to_vec();
    (status, headers, body)
}

/// `body` as JSON, or a panic showing it.
pub fn json(body: &[u8]) -> serde_json::Value {
    serde_json::from_slice(body)
        .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(body)))
}
