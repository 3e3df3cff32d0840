//! Zenoh access control for a TLS fleet (sans-IO: the `access_control` section of the router's
//! configuration, made from the fleet's robot ids).
//!
//! Default deny. A link whose client certificate has CN `rN` (mutual TLS; see
//! `agent/src/tls.rs`) may only:
//! - put under `fleetmap/<fleet>/robots/rN/*` (its own landmarks, tiles, sightings);
//! - query `fleetmap/<fleet>/robots/rN/ack`, and receive the reply;
//! - be told of the server's subscribers and queryables under `fleetmap/<fleet>/**`, so that
//!   its publishers know someone listens.
//!
//! Anything else is dropped by the router before it reaches the fusion task: a robot cannot
//! write as another robot (its put on `rM`'s key is denied), nor subscribe to the fleet's
//! traffic, and a client without a fleet certificate cannot open a link at all (mutual TLS).
//! The server's own payload check (the envelope's robot id against its key's, counted as
//! `robot_id_mismatch`) stays behind it. The list is fixed when the router starts (zenoh
//! cannot change access control at run time): a robot added with `certs` needs a server
//! restart.

use std::collections::BTreeMap;

use fleetmap_proto as proto;

/// The `access_control` section for `robots` of `fleet` (see the module docs).
pub fn fleet_access_control(fleet: &str, robots: &[String]) -> serde_json::Value {
    let prefix = format!("{}/{fleet}", proto::keys::KEY_PREFIX);
    let mut rules = vec![serde_json::json!({
        "id": "fleet-declarations",
        "permission": "allow",
        "flows": ["egress"],
        "messages": ["declare_subscriber", "declare_queryable"],
        "key_exprs": [format!("{prefix}/**")],
    })];
    let mut subjects = Vec::new();
    let mut policies = Vec::new();
    for robot in robots {
        let own = format!("{prefix}/robots/{robot}");
        rules.push(serde_json::json!({
            "id": format!("{robot}-publish"),
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["put"],
            "key_exprs": [format!("{own}/*")],
        }));
        rules.push(serde_json::json!({
            "id": format!("{robot}-ack-query"),
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["query"],
            "key_exprs": [format!("{own}/ack")],
        }));
        rules.push(serde_json::json!({
            "id": format!("{robot}-ack-reply"),
            "permission": "allow",
            "flows": ["egress"],
            "messages": ["reply"],
            "key_exprs": [format!("{own}/ack")],
        }));
        subjects.push(serde_json::json!({ "id": robot, "cert_common_names": [robot] }));
        policies.push(serde_json::json!({
            "id": robot,
            "subjects": [robot],
            "rules": [
                "fleet-declarations",
                format!("{robot}-publish"),
                format!("{robot}-ack-query"),
                format!("{robot}-ack-reply"),
            ],
        }));
    }
    serde_json::json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

/// The number of messages zenoh's access control dropped, from the router's OpenMetrics text
/// (`@/<zid>/router/metrics` with zenoh's `stats` feature): the sum of every
/// `*_network_message_dropped_payload_count` sample labelled `reason="access-control"`, in
/// both directions. `None` if the text has no drop counts at all (statistics off).
pub fn access_denied_in_metrics(text: &str) -> Option<u64> {
    let mut seen = false;
    let mut denied = 0u64;
    for line in text.lines() {
        let Some((name, rest)) = line.split_once('{') else { continue };
        if !name.ends_with("_network_message_dropped_payload_count") {
            continue;
        }
        seen = true;
        let Some((labels, value)) = rest.rsplit_once('}') else { continue };
        if labels.split(',').any(|label| label.trim() == "reason=\"access-control\"") {
            // Counters are integers; OpenMetrics may still print them as floats.
            let value = value.split_whitespace().next().and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
            denied += value as u64;
        }
    }
    seen.then_some(denied)
}

/// The messages zenoh's access control dropped on receipt, per link (transport), from the
/// router's OpenMetrics text (`@/<zid>/router/metrics` with zenoh's `stats` feature, per
/// transport, closed transports included): the sum of the
/// `zenoh_rx_network_message_dropped_payload_per_transport_bytes_count` samples labelled
/// `reason="access-control"`, keyed by the remote session id (`remote_zid`) with the common
/// name of its client certificate (`remote_cn`; `""`: none). `None` if the text has no receive
/// statistics at all (statistics off).
pub fn access_denials_in_metrics(text: &str) -> Option<BTreeMap<String, (String, u64)>> {
    const SERIES: &str = "zenoh_rx_network_message_dropped_payload_per_transport_bytes_count";
    let seen = text.contains("zenoh_rx_network_message");
    let mut denied: BTreeMap<String, (String, u64)> = BTreeMap::new();
    for line in text.lines() {
        let Some(rest) = line.strip_prefix(SERIES).and_then(|r| r.strip_prefix('{')) else { continue };
        let Some((labels, value)) = rest.rsplit_once('}') else { continue };
        let labels = parse_labels(labels);
        if labels.iter().any(|(k, v)| k == "reason" && v == "access-control") {
            let label = |name: &str| {
                labels.iter().find(|(k, _)| k == name).map(|(_, v)| v.clone()).unwrap_or_default()
            };
            // A count; OpenMetrics may print it as a float.
            let value = value.split_whitespace().next().and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
            let entry = denied.entry(label("remote_zid")).or_insert_with(|| (label("remote_cn"), 0));
            entry.1 += value as u64;
        }
    }
    seen.then_some(denied)
}

/// Access-control denials by client certificate, accumulated over the router's per-link
/// statistics (sans-IO: fed with successive metrics texts).
///
/// Zenoh keeps a closed link's series for a minute, then folds them into totals without the
/// link's labels, and a robot that reconnects gets a new link counting from zero; so a count
/// per certificate is the sum, over every link ever seen, of its last count: each update adds
/// what each link's count grew by since the previous one. Counts never go down. Links are
/// forgotten once zenoh drops their series (their counts stay in the totals), so memory is
/// bounded by the links zenoh itself holds.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DenialCounter {
    /// Per certificate common name, the denials counted.
    totals: BTreeMap<String, u64>,
    /// Per link seen in the last text, its count there.
    links: BTreeMap<String, u64>,
}

impl DenialCounter {
    /// Adds what the router's metrics `text` counts beyond the previous text; returns the
    /// certificates whose count grew, with the growth, or `None` if `text` has no statistics.
    pub fn update(&mut self, text: &str) -> Option<Vec<(String, u64)>> {
        let now = access_denials_in_metrics(text)?;
        let mut grown: BTreeMap<String, u64> = BTreeMap::new();
        for (link, (cn, count)) in &now {
            let before = self.links.get(link).copied().unwrap_or(0);
            // A link's count only grows; less would be a new link under a reused id.
            let delta = if *count >= before { count - before } else { *count };
            if delta > 0 {
                *self.totals.entry(cn.clone()).or_insert(0) += delta;
                *grown.entry(cn.clone()).or_insert(0) += delta;
            }
        }
        self.links = now.into_iter().map(|(link, (_, count))| (link, count)).collect();
        Some(grown.into_iter().collect())
    }

    /// The denials counted per certificate common name.
    pub fn totals(&self) -> &BTreeMap<String, u64> {
        &self.totals
    }
}

/// The `name="value",...` label pairs of an OpenMetrics sample, values unescaped (`\\`, `\"`,
/// `\n`).
fn parse_labels(text: &str) -> Vec<(String, String)> {
    let mut labels = Vec::new();
    let mut rest = text;
    while let Some((name, after)) = rest.split_once("=\"") {
        let mut value = String::new();
        let mut end = after.len();
        let mut chars = after.char_indices();
        while let Some((i, c)) = chars.next() {
            match c {
                '\\' => match chars.next() {
                    Some((_, 'n')) => value.push('\n'),
                    Some((_, other)) => value.push(other),
                    None => {}
                },
                '"' => {
                    end = i + 1;
                    break;
                }
                c => value.push(c),
            }
        }
        labels.push((name.trim_start_matches(',').trim().to_owned(), value));
        rest = &after[end..];
    }
    labels
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_robot_may_put_only_under_its_own_key() {
        let acl = fleet_access_control("site1", &["r1".into(), "r2".into()]);
        assert_eq!(acl["default_permission"], "deny");
        let rule =
            |id: &str| acl["rules"].as_array().unwrap().iter().find(|r| r["id"] == id).unwrap().clone();
        assert_eq!(rule("r2-publish")["key_exprs"], serde_json::json!(["fleetmap/site1/robots/r2/*"]));
        assert_eq!(rule("r2-publish")["messages"], serde_json::json!(["put"]));
        assert_eq!(rule("r1-ack-reply")["flows"], serde_json::json!(["egress"]));
        let r2 = acl["policies"].as_array().unwrap().iter().find(|p| p["id"] == "r2").unwrap();
        assert_eq!(r2["subjects"], serde_json::json!(["r2"]));
        assert!(!r2["rules"].as_array().unwrap().contains(&serde_json::json!("r1-publish")));
        // zenoh parses it.
        let mut config = zenoh::Config::default();
        config.insert_json5("access_control", &acl.to_string()).unwrap();
    }

    #[test]
    fn denials_are_summed_per_certificate_from_zenoh_statistics() {
        // As zenoh 1.10 prints them (ids shortened): two kinds of message from r2 on a closed
        // link and one on an open one, one from a link without a certificate; a congestion
        // drop, a byte sum and the aggregate series are not access-control counts per link.
        let text = r#"zenoh_rx_network_message_dropped_payload_per_transport_bytes_count{local_id="d7",priority="data",message="put",reason="access-control",remote_zid="d9",remote_cn="r2",disconnected="true"} 47
zenoh_rx_network_message_dropped_payload_per_transport_bytes_count{local_id="d7",priority="interactive-high",message="query",reason="access-control",remote_zid="d9",remote_cn="r2",disconnected="true"} 1
zenoh_rx_network_message_dropped_payload_per_transport_bytes_count{message="put",reason="access-control",remote_zid="e4",remote_cn="r2",disconnected="false"} 2.0
zenoh_rx_network_message_dropped_payload_per_transport_bytes_count{message="put",reason="access-control",remote_zid="f1",remote_cn="",disconnected="false"} 3
zenoh_rx_network_message_dropped_payload_per_transport_bytes_count{message="put",reason="congestion",remote_zid="a0",remote_cn="r1"} 9
zenoh_rx_network_message_dropped_payload_per_transport_bytes_sum{message="put",reason="access-control",remote_cn="r2"} 31533.0
zenoh_rx_network_message_dropped_payload_bytes_count{message="put",reason="access-control"} 47
# EOF
"#;
        let mut counter = DenialCounter::default();
        let grown = counter.update(text).unwrap();
        assert_eq!(grown, [(String::new(), 3), ("r2".to_owned(), 50)]);
        assert_eq!(counter.totals(), &BTreeMap::from([(String::new(), 3), ("r2".to_owned(), 50)]));
        // Statistics on, nothing denied yet; statistics off.
        let quiet = "zenoh_rx_network_message_size_count{local_id=\"d7\"} 4\n# EOF\n";
        assert_eq!(access_denials_in_metrics(quiet), Some(BTreeMap::new()));
        assert_eq!(access_denials_in_metrics("zenoh_build_info{version=\"1\"} 1\n# EOF\n"), None);
        assert_eq!(counter.update("zenoh_build_info{version=\"1\"} 1\n"), None);
        assert_eq!(counter.totals()["r2"], 50, "statistics off changes nothing");
    }

    #[test]
    fn denials_accumulate_across_closed_and_new_links() {
        let series = |zid: &str, cn: &str, count: u64| {
            format!(
                "zenoh_rx_network_message_dropped_payload_per_transport_bytes_count{{message=\"put\",reason=\"access-control\",remote_zid=\"{zid}\",remote_cn=\"{cn}\"}} {count}\n"
            )
        };
        let mut counter = DenialCounter::default();
        counter.update(&series("a1", "r2", 10)).unwrap();
        // The link denied 5 more, then closed; a minute later zenoh folded its series away.
        assert_eq!(counter.update(&series("a1", "r2", 15)).unwrap(), [("r2".to_owned(), 5)]);
        assert_eq!(counter.update("zenoh_rx_network_message_size_count{} 1\n").unwrap(), []);
        assert_eq!(counter.totals()["r2"], 15, "a folded link's denials stay counted");
        // r2 reconnects: a new link counting from zero, beside r3's first.
        let text = series("b7", "r2", 4) + &series("c3", "r3", 2);
        assert_eq!(counter.update(&text).unwrap(), [("r2".to_owned(), 4), ("r3".to_owned(), 2)]);
        assert_eq!(counter.update(&text).unwrap(), [], "the same text again adds nothing");
        assert_eq!(counter.totals(), &BTreeMap::from([("r2".to_owned(), 19), ("r3".to_owned(), 2)]));
        // Escapes in label values.
        let pair = |k: &str, v: &str| (k.to_owned(), v.to_owned());
        assert_eq!(
            parse_labels(r#"a="x\"y",b="\\",c="""#),
            [pair("a", "x\"y"), pair("b", "\\"), pair("c", "")]
        );
    }
}
