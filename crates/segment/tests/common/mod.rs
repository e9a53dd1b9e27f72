//! Helpers shared by the weight-import tests: where `.ci/run` puts the published weights and the bench venv.
#![allow(dead_code)]

use std::path::PathBuf;

/// `$MATFUSION_WEIGHTS_CACHE/<member>` (default `~/.cache/matfusion-weights`), where `.ci/run` extracts the wheels;
/// `None` (test skipped) outside CI when it is absent, a failure under CI.
pub fn weights_file(member: &str, how: &str) -> Option<PathBuf> {
    let cache = std::env::var_os("MATFUSION_WEIGHTS_CACHE")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache/matfusion-weights")))?;
    let path = cache.join(member);
    if path.is_file() {
        return Some(path);
    }
    assert!(std::env::var("CI").as_deref() != Ok("true"), "CI: {} is missing (.ci/run extracts it)", path.display());
    eprintln!("skipped: {} missing ({how})", path.display());
    None
}

/// The bench venv's Python (`$BENCH_VENV/venv/bin/python`, default `~/.cache/matfusion-bench`).
pub fn python() -> PathBuf {
    let venv = std::env::var_os("BENCH_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(std::env::var_os("HOME").unwrap_or_default()).join(".cache/matfusion-bench"));
    venv.join("venv/bin/python")
}
