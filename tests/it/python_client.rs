//! The Python client package (`clients/python`) against a real `warden serve`: its pytest suite
//! writes a dataset, uploads it, trains, watches, sets an alias, acts over `Act`, `ActBatch` and
//! `ActStream`, and checks the exceptions bad input raises. Needs `python3` with the packages of
//! `tests/interop/requirements.txt` (`tests/run.sh` installs them).

use std::process::Command;

#[test]
fn the_python_client_suite_passes_against_a_real_server() {
    let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    let suite = concat!(env!("CARGO_MANIFEST_DIR"), "/clients/python/tests");
    let o = Command::new(python)
        .args(["-m", "pytest", "-q", "-p", "no:cacheprovider", suite])
        .env("WARDEN_BIN", env!("CARGO_BIN_EXE_warden"))
        .env_remove("WARDEN_TOKEN")
        .output()
        .expect("run python3 -m pytest (see tests/run.sh for the packages)");
    let out = format!(
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "the Python client's tests failed:\n{out}");
    // Every test ran: none skipped or deselected.
    assert!(out.contains("8 passed") && !out.contains("skipped"), "{out}");
}
