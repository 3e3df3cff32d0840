//! `GET /api/v1/events`: the fleet's changes as Server-Sent Events, for the web viewer.
//!
//! Each event is one `data:` line of JSON (no SSE `event:` name, so `EventSource.onmessage`
//! sees all of them):
//!
//! ```text
//! {"type":"map","version":7}                        a new map version was published
//! {"type":"robot_joined","id":"r2"}                 a robot's first valid message, or its
//!                                                   first after being silent
//! {"type":"robot_left","id":"r2","silent_s":10.4}   no valid message for ROBOT_SILENT_AFTER_S
//! {"type":"alignment","id":"r2","aligned":true,     r2's alignment was accepted, dropped or
//!  "last_changed_s":512.3}                          its transform changed
//! ```
//!
//! A new stream starts with the current state: a `map` event for the current version, then a
//! `robot_joined` for every robot live at that moment, then an `alignment` event for every
//! robot the alignment view lists. After that, the fusion task's
//! [`VersionSignal::published`] wakes every stream (a `tokio::sync::watch`, so a slow client
//! never holds anything up and only ever sees the latest version), and a one-second tick
//! notices robots that went silent while nothing else changed. A stream sends at most one
//! `map` event per [`MIN_MAP_EVENT_INTERVAL`]: versions published in between are coalesced
//! into the newest. Comments (`:`) keep idle connections open every 15 s. Streams end when
//! the server shuts down ([`VersionSignal::close`]).
//!
//! [`FleetTracker`] is the sans-IO part (what changed between two looks at the map); the rest
//! is the async shell that feeds it.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::convert::Infallible;
use std::time::Duration;

use axum::extract::State;
use axum::response::IntoResponse;
use axum::response::sse::{Event, KeepAlive, Sse};
use serde::Serialize;
use tokio::sync::watch;

use crate::http::{AppState, MapStore, ServerClock};
use crate::map::MapVersion;

/// A robot without a valid message for this long is reported as left \[s\].
pub const ROBOT_SILENT_AFTER_S: f64 = 10.0;

/// Shortest time between two `map` events of one stream.
pub const MIN_MAP_EVENT_INTERVAL: Duration = Duration::from_millis(100);

/// How often a stream checks for silent robots when no version is published.
pub const LIVENESS_TICK: Duration = Duration::from_secs(1);

/// Interval of the keep-alive comments.
pub const KEEP_ALIVE_INTERVAL: Duration = Duration::from_secs(15);

/// One event of the stream (its JSON is the SSE `data`).
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum FleetEvent {
    /// A map version was published.
    Map {
        /// Its number.
        version: u64,
    },
    /// A robot became live: its first valid message, or its first after a silence.
    RobotJoined {
        /// Robot id.
        id: String,
    },
    /// A robot sent no valid message for [`ROBOT_SILENT_AFTER_S`].
    RobotLeft {
        /// Robot id.
        id: String,
        /// Seconds since its last valid message (`null` if the map no longer has the robot).
        silent_s: Option<f64>,
    },
    /// A robot's alignment changed: accepted, dropped, or a new `world_from_robot`
    /// (`GET /api/v1/alignment?robot=ID` has the details).
    Alignment {
        /// Robot id.
        id: String,
        /// Whether its `world_from_robot` is accepted now.
        aligned: bool,
        /// Server time of the change \[s\].
        last_changed_s: Option<f64>,
    },
}

/// What one stream has told its client so far; [`Self::update`] gives what changed since.
/// Sans-IO: the time is passed in.
#[derive(Debug, Clone)]
pub struct FleetTracker {
    silent_after_s: f64,
    version: Option<u64>,
    live: BTreeSet<String>,
    /// Per robot, the alignment last told: `(aligned, last_changed_s)`.
    alignment: BTreeMap<String, (bool, Option<f64>)>,
}

impl FleetTracker {
    /// A tracker that has told nothing yet; robots are live while their last valid message
    /// is at most `silent_after_s` old.
    pub fn new(silent_after_s: f64) -> Self {
        Self { silent_after_s, version: None, live: BTreeSet::new(), alignment: BTreeMap::new() }
    }

    /// The events that bring a client from what it was told to `map` at server time `now_s`:
    /// `map` first (if the version differs), then robots that left, then robots that joined,
    /// then alignment changes, each by id.
    pub fn update(&mut self, map: &MapVersion, now_s: f64) -> Vec<FleetEvent> {
        let mut events = Vec::new();
        if self.version != Some(map.version) {
            self.version = Some(map.version);
            events.push(FleetEvent::Map { version: map.version });
        }
        let silent_s = |id: &str| {
            map.robots
                .get(id)
                .and_then(|s| s.last_message_s.filter(|t| t.is_finite() && s.messages > 0))
                .map(|t| (now_s - t).max(0.0))
        };
        let live: BTreeSet<String> = map
            .robots
            .keys()
            .filter(|id| silent_s(id).is_some_and(|s| s <= self.silent_after_s))
            .cloned()
            .collect();
        for id in self.live.difference(&live) {
            events.push(FleetEvent::RobotLeft { id: id.clone(), silent_s: silent_s(id) });
        }
        for id in live.difference(&self.live) {
            events.push(FleetEvent::RobotJoined { id: id.clone() });
        }
        self.live = live;
        for robot in &map.alignment.robots {
            let told = (robot.aligned, robot.last_changed_s);
            if self.alignment.get(&robot.id) != Some(&told) {
                self.alignment.insert(robot.id.clone(), told);
                events.push(FleetEvent::Alignment {
                    id: robot.id.clone(),
                    aligned: robot.aligned,
                    last_changed_s: robot.last_changed_s,
                });
            }
        }
        events
    }
}

/// What the watch carries: the newest published version number, or that the server stops.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Published {
    Version(u64),
    Closed,
}

/// The fusion task's "a new version is in the store" signal, which every event stream waits
/// on; cloned into [`AppState`].
#[derive(Debug, Clone)]
pub struct VersionSignal {
    tx: watch::Sender<Published>,
}

impl VersionSignal {
    /// A signal whose current value is `version`.
    pub fn new(version: u64) -> Self {
        Self { tx: watch::Sender::new(Published::Version(version)) }
    }

    /// Wakes every stream: `version` is now in the [`MapStore`]. Ignored after [`Self::close`].
    pub fn published(&self, version: u64) {
        self.tx.send_if_modified(|current| {
            let changed = *current != Published::Closed && *current != Published::Version(version);
            if changed {
                *current = Published::Version(version);
            }
            changed
        });
    }

    /// Ends every event stream (and refuses new ones), so that a graceful HTTP shutdown does
    /// not wait for clients that would never hang up.
    pub fn close(&self) {
        self.tx.send_replace(Published::Closed);
    }

    /// Whether [`Self::close`] was called.
    pub fn is_closed(&self) -> bool {
        *self.tx.borrow() == Published::Closed
    }

    /// A receiver that sees every later [`Self::published`] / [`Self::close`] (the value's
    /// content is private: read the [`MapStore`] after a change).
    pub(crate) fn subscribe(&self) -> watch::Receiver<Published> {
        self.tx.subscribe()
    }
}

/// One client's stream state.
struct Stream {
    rx: watch::Receiver<Published>,
    map: MapStore,
    clock: ServerClock,
    tracker: FleetTracker,
    tick: tokio::time::Interval,
    pending: VecDeque<FleetEvent>,
    started: bool,
    last_look: tokio::time::Instant,
}

impl Stream {
    /// The next event, waiting for a new version or the liveness tick; `None` once closed.
    async fn next(&mut self) -> Option<FleetEvent> {
        loop {
            if let Some(event) = self.pending.pop_front() {
                return Some(event);
            }
            if self.started {
                tokio::select! {
                    changed = self.rx.changed() => {
                        if changed.is_err() {
                            return None;
                        }
                        // Coalesce: whatever is published until then is seen as one version.
                        tokio::time::sleep_until(self.last_look + MIN_MAP_EVENT_INTERVAL).await;
                    }
                    _ = self.tick.tick() => {}
                }
            }
            self.started = true;
            if *self.rx.borrow_and_update() == Published::Closed {
                return None;
            }
            self.last_look = tokio::time::Instant::now();
            let map = self.map.load();
            self.pending.extend(self.tracker.update(&map, self.clock.now_s()));
        }
    }
}

/// `GET /api/v1/events`.
#[utoipa::path(get, path = "/api/v1/events", tag = "map",
    summary = "Server-Sent Events: new map versions, robots joining and leaving, alignment changes",
    description = "One JSON `FleetEvent` per `data:` line; a new stream starts with the current state.",
    responses((status = 200, description = "An event stream", body = FleetEvent, content_type = "text/event-stream")))]
pub async fn events(State(state): State<AppState>) -> impl IntoResponse {
    let mut tick = tokio::time::interval(LIVENESS_TICK);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let stream = Stream {
        rx: state.events.subscribe(),
        map: state.map.clone(),
        clock: state.clock,
        tracker: FleetTracker::new(ROBOT_SILENT_AFTER_S),
        tick,
        pending: VecDeque::new(),
        started: false,
        last_look: tokio::time::Instant::now(),
    };
    let stream = futures_util::stream::unfold(stream, |mut stream| async move {
        let event = stream.next().await?;
        Some((Ok::<_, Infallible>(sse_event(&event)), stream))
    });
    Sse::new(stream).keep_alive(KeepAlive::new().interval(KEEP_ALIVE_INTERVAL))
}

fn sse_event(event: &FleetEvent) -> Event {
    // A `FleetEvent` is strings and finite numbers: serialization cannot fail.
    Event::default().data(serde_json::to_string(event).expect("a fleet event serializes"))
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;
    use std::sync::Arc;

    use super::*;
    use crate::map::{MapView, RobotStatus};

    fn version(n: u64, robots: &[(&str, Option<f64>)]) -> MapVersion {
        let statuses: HashMap<String, RobotStatus> = robots
            .iter()
            .map(|&(id, last)| {
                let mut status = RobotStatus::rejected_only(id, 0);
                if let Some(t) = last {
                    status.messages = 1;
                    status.last_message_s = Some(t);
                }
                (id.to_owned(), status)
            })
            .collect();
        let view = MapView {
            version: n,
            frame: "world",
            landmarks: Vec::new(),
            robots: Vec::new(),
            layers: Vec::new(),
        };
        let alignment = crate::map::AlignmentView {
            version: n,
            mode: crate::alignment::StartPoseMode::Known,
            anchor: None,
            robots: Vec::new(),
        };
        MapVersion::new(1, view, statuses, Default::default(), Arc::default(), alignment, 0.0)
    }

    fn joined(id: &str) -> FleetEvent {
        FleetEvent::RobotJoined { id: id.into() }
    }

    #[test]
    fn tracker_reports_versions_joins_and_silences_once_each() {
        let mut tracker = FleetTracker::new(10.0);
        // First look: the version, then every live robot; a robot with only rejected
        // messages is not live.
        let v1 = version(1, &[("r2", Some(0.5)), ("r1", Some(1.0)), ("bad", None)]);
        assert_eq!(tracker.update(&v1, 2.0), [FleetEvent::Map { version: 1 }, joined("r1"), joined("r2")]);
        assert_eq!(tracker.update(&v1, 2.0), []);
        // r2 silent for 10.5 s, r1 kept alive by a new version.
        let v2 = version(2, &[("r2", Some(0.5)), ("r1", Some(10.0)), ("bad", None)]);
        assert_eq!(
            tracker.update(&v2, 11.0),
            [FleetEvent::Map { version: 2 }, FleetEvent::RobotLeft { id: "r2".into(), silent_s: Some(10.5) }]
        );
        // Exactly at the limit a robot is still live; past it, it leaves (no new version).
        assert_eq!(tracker.update(&v2, 20.0), []);
        assert_eq!(
            tracker.update(&v2, 20.25),
            [FleetEvent::RobotLeft { id: "r1".into(), silent_s: Some(10.25) }]
        );
        // r2 talks again: it rejoins.
        let v3 = version(3, &[("r2", Some(21.0)), ("r1", Some(10.0))]);
        assert_eq!(tracker.update(&v3, 21.0), [FleetEvent::Map { version: 3 }, joined("r2")]);
    }

    #[test]
    fn tracker_reports_each_alignment_change_once() {
        use crate::alignment::AlignmentStatus;
        use crate::map::RobotAlignmentView;
        let with_alignment = |n: u64, robots: &[(&str, bool, Option<f64>)]| {
            let mut v = version(n, &[]);
            let views = robots
                .iter()
                .map(|&(id, aligned, changed)| {
                    let status =
                        AlignmentStatus { aligned, last_changed_s: changed, ..AlignmentStatus::unaligned() };
                    RobotAlignmentView::new(id, &status, None, Default::default())
                })
                .collect();
            v.alignment = Arc::new(crate::map::AlignmentView {
                version: n,
                mode: crate::alignment::StartPoseMode::Estimate,
                anchor: Some("r1".into()),
                robots: views,
            });
            v
        };
        let told =
            |id: &str, aligned, at| FleetEvent::Alignment { id: id.into(), aligned, last_changed_s: at };
        let mut tracker = FleetTracker::new(10.0);
        let v1 = with_alignment(1, &[("r1", true, Some(0.0)), ("r2", false, None)]);
        assert_eq!(
            tracker.update(&v1, 1.0),
            [FleetEvent::Map { version: 1 }, told("r1", true, Some(0.0)), told("r2", false, None)]
        );
        // A new version with the same alignments says only "map".
        let v2 = with_alignment(2, &[("r1", true, Some(0.0)), ("r2", false, None)]);
        assert_eq!(tracker.update(&v2, 2.0), [FleetEvent::Map { version: 2 }]);
        // r2 aligned, then its transform re-estimated (same flag, new time), then dropped.
        let v3 = with_alignment(3, &[("r1", true, Some(0.0)), ("r2", true, Some(2.5))]);
        assert_eq!(tracker.update(&v3, 3.0), [FleetEvent::Map { version: 3 }, told("r2", true, Some(2.5))]);
        let v4 = with_alignment(4, &[("r1", true, Some(0.0)), ("r2", true, Some(3.5))]);
        assert_eq!(tracker.update(&v4, 4.0), [FleetEvent::Map { version: 4 }, told("r2", true, Some(3.5))]);
        let v5 = with_alignment(5, &[("r1", true, Some(0.0)), ("r2", false, Some(4.5))]);
        assert_eq!(tracker.update(&v5, 5.0), [FleetEvent::Map { version: 5 }, told("r2", false, Some(4.5))]);
    }

    #[test]
    fn events_serialize_as_documented() {
        let json = |e: &FleetEvent| serde_json::to_string(e).unwrap();
        assert_eq!(json(&FleetEvent::Map { version: 7 }), r#"{"type":"map","version":7}"#);
        assert_eq!(json(&joined("r2")), r#"{"type":"robot_joined","id":"r2"}"#);
        assert_eq!(
            json(&FleetEvent::RobotLeft { id: "r2".into(), silent_s: Some(10.5) }),
            r#"{"type":"robot_left","id":"r2","silent_s":10.5}"#
        );
        assert_eq!(
            json(&FleetEvent::Alignment { id: "r2".into(), aligned: true, last_changed_s: Some(512.25) }),
            r#"{"type":"alignment","id":"r2","aligned":true,"last_changed_s":512.25}"#
        );
    }

    #[test]
    fn signal_wakes_only_on_new_versions_and_stays_closed() {
        let signal = VersionSignal::new(0);
        let mut rx = signal.subscribe();
        rx.borrow_and_update();
        signal.published(0);
        assert!(!rx.has_changed().unwrap());
        signal.published(1);
        assert!(rx.has_changed().unwrap());
        assert_eq!(*rx.borrow_and_update(), Published::Version(1));
        signal.close();
        signal.published(2);
        assert!(signal.is_closed());
        assert_eq!(*rx.borrow_and_update(), Published::Closed);
    }

    /// The event stream of `app(state)`, through `oneshot` (no socket).
    async fn open_stream(state: &AppState) -> axum::body::BodyDataStream {
        use tower::ServiceExt;
        let request = axum::http::Request::get("/api/v1/events").body(axum::body::Body::empty()).unwrap();
        let response = crate::app(state.clone()).oneshot(request).await.unwrap();
        assert_eq!(response.status(), axum::http::StatusCode::OK);
        assert_eq!(response.headers()[axum::http::header::CONTENT_TYPE], "text/event-stream");
        assert_eq!(response.headers()[axum::http::header::CACHE_CONTROL], "no-cache");
        response.into_body().into_data_stream()
    }

    /// The next SSE frame of `body`, as text (within 5 s).
    async fn next_frame(body: &mut axum::body::BodyDataStream) -> String {
        use futures_util::StreamExt;
        let frame = tokio::time::timeout(Duration::from_secs(5), body.next())
            .await
            .expect("an event within 5 s")
            .expect("the stream is open")
            .unwrap();
        String::from_utf8(frame.to_vec()).unwrap()
    }

    #[tokio::test]
    async fn a_new_stream_starts_with_the_current_version() {
        let state = AppState::new(Arc::new(arc_swap::ArcSwap::from_pointee(version(4, &[]))));
        let mut body = open_stream(&state).await;
        assert_eq!(next_frame(&mut body).await, "data: {\"type\":\"map\",\"version\":4}\n\n");
    }

    #[tokio::test]
    async fn a_published_version_and_a_new_robot_become_events_and_close_ends_the_stream() {
        let state = AppState::new(Arc::new(arc_swap::ArcSwap::from_pointee(version(0, &[]))));
        let mut body = open_stream(&state).await;
        assert_eq!(next_frame(&mut body).await, "data: {\"type\":\"map\",\"version\":0}\n\n");

        // What the fusion task does: store the version, then signal it.
        state.map.store(Arc::new(version(1, &[("r1", Some(state.clock.now_s()))])));
        state.events.published(1);
        assert_eq!(next_frame(&mut body).await, "data: {\"type\":\"map\",\"version\":1}\n\n");
        assert_eq!(next_frame(&mut body).await, "data: {\"type\":\"robot_joined\",\"id\":\"r1\"}\n\n");

        state.events.close();
        use futures_util::StreamExt;
        let end = tokio::time::timeout(Duration::from_secs(5), body.next()).await.expect("the stream ends");
        assert!(end.is_none(), "{end:?}");
    }
}
