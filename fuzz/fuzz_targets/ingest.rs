//! The server's receive path: `ServerCore::handle_keyed_message` (key parsing, decode,
//! validation, the robot-id and body-kind checks, fusion) on a sequence of arbitrary
//! messages, then `ServerCore::snapshot` (fused map, grid merge, alignment, JSON).
//!
//! Input: records `[flags, len_lo, len_hi, payload…]` (the length is cut to what is left).
//! `flags` bit 0 picks the landmark or the grid topic (bits 6–7 not both zero: the sightings
//! topic); bit 1 takes the key's robot id from the
//! payload (when it decodes) instead of `robot-1`; bit 2 publishes on another fleet; bit 3
//! builds a version after the message. The first byte of the input, bit 0, runs the core in
//! `Estimate` (unknown start poses) mode.
//!
//! Properties checked: a rejected message is counted and never applied (the ARCHITECTURE
//! invariant "bad input is rejected and counted, never applied"): the accepted, applied and
//! stale counts and the fused landmarks stay exactly as they were; an accepted message
//! decodes and is counted as accepted; every built version's JSON is valid JSON.
#![no_main]

use fleetmap_proto::{self as proto, keys::TopicKind};
use fleetmap_server::alignment::StartPoseMode;
use fleetmap_server::core::{CoreConfig, ServerCore};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&mode, mut rest)) = data.split_first() else { return };
    let start_pose = if mode & 1 == 0 { StartPoseMode::Known } else { StartPoseMode::Estimate };
    let mut core = ServerCore::new(CoreConfig { start_pose, ..CoreConfig::default() });
    let mut now_s = 0.0;
    while let [flags, lo, hi, tail @ ..] = rest {
        let len = usize::from(u16::from_le_bytes([*lo, *hi])).min(tail.len());
        let (payload, next) = tail.split_at(len);
        rest = next;
        now_s += 0.25;

        let kind = match (flags & 1, flags >> 6) {
            (0, 0) => TopicKind::Landmarks,
            (_, 0) => TopicKind::Grid,
            _ => TopicKind::Sightings,
        };
        let decoded = proto::decode(payload).ok();
        let robot = match &decoded {
            Some(envelope) if flags & 2 != 0 => envelope.robot_id.as_str(),
            _ => "robot-1",
        };
        let fleet = if flags & 4 == 0 { proto::keys::DEFAULT_FLEET } else { "other" };
        let key = proto::keys::robot_topic(fleet, robot, kind);

        let before = core.stats();
        let fused_before = format!("{:?}", core.fused_landmarks());
        let after = match core.handle_keyed_message(now_s, &key, payload) {
            Ok(_) => {
                assert!(decoded.is_some(), "an accepted message decodes");
                let after = core.stats();
                assert_eq!(after.accepted, before.accepted + 1);
                after
            }
            Err(_) => {
                let after = core.stats();
                assert_eq!(after.rejected, before.rejected + 1);
                assert_eq!(
                    (after.accepted, after.applied, after.stale),
                    (before.accepted, before.applied, before.stale)
                );
                assert_eq!(
                    format!("{:?}", core.fused_landmarks()),
                    fused_before,
                    "a rejected message was applied"
                );
                after
            }
        };
        assert_eq!(after.received, before.received + 1);

        if flags & 8 != 0
            && let Some(version) = core.snapshot(now_s)
        {
            serde_json::from_slice::<serde_json::Value>(&version.json).expect("a version's JSON parses");
        }
    }
});
