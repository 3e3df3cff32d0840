//! `fleetmap-server demo --duration` exits 0 and prints one JSON report line.

use std::process::Command;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

#[test]
fn demo_with_duration_prints_one_json_line() {
    let output = Command::new(env!("CARGO_BIN_EXE_fleetmap-server"))
        .args(["demo", "--duration", "20", "--speed", "0"])
        .args(["--http", &format!("127.0.0.1:{}", free_port())])
        .args(["--zenoh", &format!("tcp/127.0.0.1:{}", free_port())])
        .env("RUST_LOG", "warn")
        .output()
        .expect("running fleetmap-server demo");
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "demo failed: {}\nstdout: {stdout}\nstderr: {stderr}", output.status);
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 1, "expected one line on stdout, got {stdout:?}");
    let report: serde_json::Value = serde_json::from_str(lines[0]).expect("the line is JSON");
    for field in [
        "robots",
        "landmarks_true",
        "landmarks_fused",
        "landmark_rmse_m",
        "messages",
        "max_message_bytes",
        "bytes_total",
        "wall_s",
    ] {
        assert!(report.get(field).is_some(), "missing {field}: {report}");
    }
    assert_eq!(report["robots"], 4);
    assert_eq!(report["robots_reported"], 4);
    assert_eq!(report["landmarks_true"], 200);
    assert!(report["landmarks_fused"].as_u64().unwrap() > 20, "{report}");
    assert!(report["landmark_rmse_m"].as_f64().unwrap().is_finite(), "{report}");
    // 4 robots × 20 s at 2 messages/s, plus the final flushes.
    assert!(report["messages"].as_u64().unwrap() >= 160, "{report}");
    assert_eq!(report["messages_received"], report["messages"], "{report}");
    let max_bytes = report["max_message_bytes"].as_u64().unwrap();
    assert!(max_bytes > 0 && max_bytes <= fleetmap_proto::MAX_ENVELOPE_BYTES_WORST_CASE as u64, "{report}");
}
