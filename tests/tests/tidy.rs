//! Tidy: the architecture invariants of ARCHITECTURE.md, checked as an ordinary test.
//!
//! Each check greps the source tree; a failure names the file and line that broke the rule.

use std::path::{Path, PathBuf};

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ sits in the workspace root").to_path_buf()
}

fn rust_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else { continue };
        for entry in entries.flatten() {
            let path = entry.path();
            if path.is_dir() {
                if path.file_name().is_some_and(|n| n != "target") {
                    stack.push(path);
                }
            } else if path.extension().is_some_and(|e| e == "rs") {
                out.push(path);
            }
        }
    }
    out.sort();
    out
}

/// Lines of non-test code: everything before the first `#[cfg(test)]`, skipping comments.
fn code_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .take_while(|(_, l)| !l.trim_start().starts_with("#[cfg(test)]"))
        .filter(|(_, l)| {
            let t = l.trim_start();
            !(t.starts_with("//") || t.starts_with("*"))
        })
        .map(|(i, l)| (i + 1, l))
}

#[test]
fn pure_crates_do_no_io_read_no_clock_and_use_no_global_rng() {
    let forbidden = [
        "Instant::now",
        "SystemTime::now",
        "thread_rng(",
        "rand::rng()",
        "std::fs",
        "std::net",
        "tokio",
        "zenoh",
        "axum",
        "println!",
    ];
    let mut violations = Vec::new();
    for krate in ["slam", "sim"] {
        for file in rust_files(&workspace_root().join(krate).join("src")) {
            let text = std::fs::read_to_string(&file).unwrap();
            for (line_no, line) in code_lines(&text) {
                for pattern in forbidden {
                    if line.contains(pattern) {
                        violations.push(format!("{}:{line_no}: `{pattern}`", file.display()));
                    }
                }
            }
        }
        let manifest = std::fs::read_to_string(workspace_root().join(krate).join("Cargo.toml")).unwrap();
        for dep in ["tokio", "zenoh", "axum", "hyper", "reqwest", "serde_json"] {
            if manifest.lines().any(|l| l.trim_start().starts_with(dep)) {
                violations.push(format!("{krate}/Cargo.toml depends on {dep}"));
            }
        }
    }
    assert!(violations.is_empty(), "pure crates broke the rules:\n{}", violations.join("\n"));
}

#[test]
fn only_proto_touches_the_wire_codec() {
    let mut violations = Vec::new();
    for krate in ["slam", "sim", "agent", "server"] {
        for file in rust_files(&workspace_root().join(krate).join("src")) {
            let text = std::fs::read_to_string(&file).unwrap();
            for (line_no, line) in code_lines(&text) {
                if line.contains("bincode") {
                    violations.push(format!("{}:{line_no}", file.display()));
                }
            }
        }
    }
    assert!(violations.is_empty(), "bincode used outside proto:\n{}", violations.join("\n"));
}

#[test]
fn cores_do_not_await() {
    let mut violations = Vec::new();
    // The cores, and the sans-IO modules beside them.
    for core in [
        "agent/src/core.rs",
        "agent/src/grid_core.rs",
        "agent/src/replay.rs",
        "server/src/core.rs",
        "server/src/alignment.rs",
        "server/src/sightings.rs",
        "agent/src/sightings.rs",
        "server/src/grid.rs",
        "server/src/grid_render.rs",
        "server/src/delta.rs",
        "server/src/durable.rs",
        "server/src/trajectory.rs",
        "server/src/export.rs",
        "server/src/query.rs",
    ] {
        let path = workspace_root().join(core);
        let Ok(text) = std::fs::read_to_string(&path) else {
            violations.push(format!("{core} is missing"));
            continue;
        };
        for (line_no, line) in code_lines(&text) {
            if line.contains(".await") || line.contains("async fn") || line.contains("Instant::now") {
                violations.push(format!("{core}:{line_no}: {}", line.trim()));
            }
        }
    }
    assert!(violations.is_empty(), "sans-IO cores broke the rules:\n{}", violations.join("\n"));
}

#[test]
fn every_module_has_a_doc_comment() {
    let mut missing = Vec::new();
    for krate in ["proto", "slam", "sim", "agent", "server", "tests", "fuzz"] {
        for file in rust_files(&workspace_root().join(krate)) {
            let text = std::fs::read_to_string(&file).unwrap();
            let first = text.lines().find(|l| !l.trim().is_empty()).unwrap_or("");
            if !first.starts_with("//!") {
                missing.push(file.display().to_string());
            }
        }
    }
    assert!(missing.is_empty(), "files without a `//!` module doc:\n{}", missing.join("\n"));
}

#[test]
fn fuzz_targets_are_outside_the_workspace_and_each_has_seeds() {
    let root = workspace_root();
    let workspace = std::fs::read_to_string(root.join("Cargo.toml")).unwrap();
    assert!(workspace.contains("exclude = [\"fuzz\"]"), "the root workspace must exclude fuzz/");
    let manifest = std::fs::read_to_string(root.join("fuzz/Cargo.toml")).unwrap();
    let targets: Vec<&str> = manifest
        .lines()
        .filter_map(|l| l.strip_prefix("path = \"fuzz_targets/")?.strip_suffix(".rs\""))
        .collect();
    assert!(targets.len() >= 3, "fuzz targets: {targets:?}");
    let mut problems = Vec::new();
    for target in targets {
        let seeds = std::fs::read_dir(root.join("fuzz/corpus").join(target)).map_or(0, |d| d.count());
        if seeds == 0 {
            problems.push(format!("fuzz target {target} has no seeds in fuzz/corpus/{target}/"));
        }
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}
