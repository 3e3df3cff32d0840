//! `GET /metrics`: the server's metrics in the Prometheus text format (0.0.4), through the
//! `prometheus-client` crate.
//!
//! | metric | type | labels | what |
//! |---|---|---|---|
//! | `fleetmap_robot_messages_received_total` | counter | `robot` | messages the core handled for the robot (valid + rejected) |
//! | `fleetmap_robot_messages_applied_total` | counter | `robot` | valid messages that changed something |
//! | `fleetmap_robot_messages_rejected_total` | counter | `robot` | messages rejected (counted by the key's robot id) |
//! | `fleetmap_robot_messages_duplicate_total` | counter | `robot` | messages whose `(epoch, seq)` was received already (within the core's window) |
//! | `fleetmap_robot_duplicates_applied_total` | counter | `robot` | of those, messages that changed something (0 unless fusion double-applies) |
//! | `fleetmap_map_version` | gauge | | the published map version |
//! | `fleetmap_ingest_samples_received_total`, `…_dropped_total` | counter | | zenoh samples received, dropped on a full queue |
//! | `fleetmap_zenoh_access_denied_total` | counter | `certificate` | messages the router's access control dropped, by the link's client certificate CN (TLS fleets) |
//! | `fleetmap_fusion_latency_seconds` | histogram | | per sample: from the zenoh callback to the publication of the map version that includes it |
//! | `fleetmap_http_request_duration_seconds` | histogram | `route`, `method` | handler time per matched route (`unmatched` for 404s) |
//!
//! The per-robot counters and the version are read from the current [`MapVersion`] at scrape
//! time (the core already counts them; nothing is counted twice), the histograms are observed
//! as things happen. Robot ids are bounded by the core's `max_robots`, so label cardinality
//! is bounded too.

use std::collections::BTreeMap;
use std::time::Duration;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

use crate::http::IngestStats;
use crate::map::MapVersion;

/// The `Content-Type` of `GET /metrics`.
pub const CONTENT_TYPE: &str = prometheus_client::encoding::prometheus_text::CONTENT_TYPE;

/// The route label of a request that matched no route.
pub const UNMATCHED_ROUTE: &str = "unmatched";

/// Labels of the HTTP histogram.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RouteLabels {
    route: String,
    method: String,
}

/// Labels of the access-control denials: the client certificate's common name.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct CertificateLabels {
    certificate: String,
}

/// Labels of the per-robot counters.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RobotLabels {
    robot: String,
}

/// The metrics observed as things happen (the rest is read at scrape time).
#[derive(Debug)]
pub struct Metrics {
    registry: Registry,
    fusion_latency: Histogram,
    http_duration: Family<RouteLabels, Histogram>,
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    /// Fresh histograms: fusion latency from 0.1 ms to ~1.6 s, HTTP durations from 10 µs to
    /// ~2.6 s (factor 2 between buckets).
    pub fn new() -> Self {
        let fusion_latency = Histogram::new(exponential_buckets(1e-4, 2.0, 15));
        let http_duration = Family::<RouteLabels, Histogram>::new_with_constructor(|| {
            Histogram::new(exponential_buckets(1e-5, 2.0, 19))
        });
        let mut registry = Registry::default();
        registry.register(
            "fleetmap_fusion_latency_seconds",
            "Time from receiving a sample to publishing the map version that includes it",
            fusion_latency.clone(),
        );
        registry.register(
            "fleetmap_http_request_duration_seconds",
            "Time to answer an HTTP request, by matched route",
            http_duration.clone(),
        );
        Self { registry, fusion_latency, http_duration }
    }

    /// Records one sample's fusion latency.
    pub fn observe_fusion_latency(&self, latency: Duration) {
        self.fusion_latency.observe(latency.as_secs_f64());
    }

    /// Records one HTTP request on `route` (the matched path pattern, or [`UNMATCHED_ROUTE`]).
    pub fn observe_http(&self, route: &str, method: &str, duration: Duration) {
        let labels = RouteLabels { route: route.to_owned(), method: method.to_owned() };
        self.http_duration.get_or_create(&labels).observe(duration.as_secs_f64());
    }

    /// The text exposition of every metric, with the per-robot counters and the version of
    /// `version`, the receive-path counters `ingest` and the access-control denials by
    /// certificate `access_denied`.
    pub fn encode(
        &self,
        version: &MapVersion,
        ingest: IngestStats,
        access_denied: &BTreeMap<String, u64>,
    ) -> String {
        let scrape = scrape_registry(version, ingest, access_denied);
        let mut text = String::new();
        // Writing into a String cannot fail; the encoder only fails on the writer's errors.
        prometheus_client::encoding::prometheus_text::encode(&mut text, &scrape)
            .expect("encoding into a String");
        prometheus_client::encoding::prometheus_text::encode(&mut text, &self.registry)
            .expect("encoding into a String");
        text
    }
}

/// The metrics read from a map version, in a registry built for one scrape.
fn scrape_registry(
    version: &MapVersion,
    ingest: IngestStats,
    access_denied: &BTreeMap<String, u64>,
) -> Registry {
    let received = Family::<RobotLabels, Counter>::default();
    let applied = Family::<RobotLabels, Counter>::default();
    let rejected = Family::<RobotLabels, Counter>::default();
    let duplicates = Family::<RobotLabels, Counter>::default();
    let duplicates_applied = Family::<RobotLabels, Counter>::default();
    let mut robots: Vec<_> = version.robots.values().collect();
    robots.sort_unstable_by(|a, b| a.id.cmp(&b.id));
    for status in robots {
        let labels = RobotLabels { robot: status.id.clone() };
        received.get_or_create(&labels).inc_by(status.messages + status.rejected);
        applied.get_or_create(&labels).inc_by(status.messages.saturating_sub(status.stale));
        rejected.get_or_create(&labels).inc_by(status.rejected);
        duplicates.get_or_create(&labels).inc_by(status.duplicates);
        duplicates_applied.get_or_create(&labels).inc_by(status.duplicates_applied);
    }
    let map_version = Gauge::<i64>::default();
    map_version.set(i64::try_from(version.version).unwrap_or(i64::MAX));
    let samples_received = Counter::<u64>::default();
    samples_received.inc_by(ingest.received);
    let samples_dropped = Counter::<u64>::default();
    samples_dropped.inc_by(ingest.dropped);
    let denied = Family::<CertificateLabels, Counter>::default();
    for (certificate, count) in access_denied {
        denied.get_or_create(&CertificateLabels { certificate: certificate.clone() }).inc_by(*count);
    }

    let mut registry = Registry::default();
    registry.register(
        "fleetmap_robot_messages_received",
        "Messages handled per robot (valid and rejected)",
        received,
    );
    registry.register(
        "fleetmap_robot_messages_applied",
        "Valid messages that changed the map, per robot",
        applied,
    );
    registry.register("fleetmap_robot_messages_rejected", "Messages rejected, per key robot id", rejected);
    registry.register(
        "fleetmap_robot_messages_duplicate",
        "Messages received again with an (epoch, seq) already seen, per robot",
        duplicates,
    );
    registry.register(
        "fleetmap_robot_duplicates_applied",
        "Duplicate messages that changed the map, per robot (0 unless fusion double-applies)",
        duplicates_applied,
    );
    registry.register("fleetmap_map_version", "The published map version", map_version);
    registry.register("fleetmap_ingest_samples_received", "Zenoh samples received", samples_received);
    registry.register(
        "fleetmap_ingest_samples_dropped",
        "Zenoh samples dropped on a full queue",
        samples_dropped,
    );
    registry.register(
        "fleetmap_zenoh_access_denied",
        "Messages the zenoh router's access control dropped, by the link's client certificate CN",
        denied,
    );
    registry
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `name{labels} value` lines of a text exposition, comments skipped.
    fn samples(text: &str) -> Vec<(String, f64)> {
        text.lines()
            .filter(|l| !l.starts_with('#') && !l.is_empty())
            .map(|l| {
                let (name, value) = l.rsplit_once(' ').unwrap_or_else(|| panic!("sample line {l:?}"));
                (name.to_owned(), value.parse().unwrap_or_else(|_| panic!("value of {l:?}")))
            })
            .collect()
    }

    fn value(text: &str, name: &str) -> Option<f64> {
        samples(text).into_iter().find(|(n, _)| n == name).map(|(_, v)| v)
    }

    #[test]
    fn histograms_count_observations_by_label() {
        let metrics = Metrics::new();
        metrics.observe_fusion_latency(Duration::from_micros(150));
        metrics.observe_fusion_latency(Duration::from_millis(3));
        metrics.observe_http("/api/v1/map", "GET", Duration::from_micros(40));
        metrics.observe_http("/api/v1/map", "GET", Duration::from_micros(60));
        metrics.observe_http(UNMATCHED_ROUTE, "GET", Duration::from_micros(5));
        let text = metrics.encode(
            &MapVersion::empty(1),
            IngestStats { received: 5, dropped: 1, ..Default::default() },
            &BTreeMap::from([("r2".to_owned(), 48)]),
        );
        assert_eq!(value(&text, "fleetmap_fusion_latency_seconds_count"), Some(2.0));
        // 150 µs lies above the 0.1 ms bucket and within the 0.2 ms one.
        assert_eq!(value(&text, "fleetmap_fusion_latency_seconds_bucket{le=\"0.0001\"}"), Some(0.0));
        assert_eq!(value(&text, "fleetmap_fusion_latency_seconds_bucket{le=\"0.0002\"}"), Some(1.0));
        assert_eq!(
            value(
                &text,
                "fleetmap_http_request_duration_seconds_count{route=\"/api/v1/map\",method=\"GET\"}"
            ),
            Some(2.0)
        );
        assert_eq!(
            value(&text, "fleetmap_http_request_duration_seconds_count{route=\"unmatched\",method=\"GET\"}"),
            Some(1.0)
        );
        assert_eq!(value(&text, "fleetmap_map_version"), Some(0.0));
        assert_eq!(value(&text, "fleetmap_ingest_samples_dropped_total"), Some(1.0));
        assert_eq!(value(&text, "fleetmap_zenoh_access_denied_total{certificate=\"r2\"}"), Some(48.0));
        assert!(text.contains("# TYPE fleetmap_fusion_latency_seconds histogram"), "{text}");
    }
}
