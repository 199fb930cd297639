//! The rooms' allowed imports (docs/architecture.md): a forbidden `crate::…` path in a room's
//! source fails here.

use std::path::Path;

fn sources(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        let p = e.unwrap().path();
        if p.is_dir() {
            sources(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// Every `crate::<room>` a room's files name, with the file and line.
fn imports(room: &str) -> Vec<(String, String)> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("src").join(room);
    let mut files = Vec::new();
    sources(&root, &mut files);
    assert!(!files.is_empty(), "no sources under {}", root.display());
    let mut found = Vec::new();
    for f in files {
        let text = std::fs::read_to_string(&f).unwrap();
        for (n, line) in text.lines().enumerate() {
            let mut rest = line;
            while let Some(i) = rest.find("crate::") {
                rest = &rest[i + "crate::".len()..];
                let name: String = rest
                    .chars()
                    .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                    .collect();
                found.push((name, format!("{}:{}", f.display(), n + 1)));
            }
        }
    }
    found
}

fn check(room: &str, forbidden: &[&str]) {
    let bad: Vec<_> = imports(room)
        .into_iter()
        .filter(|(name, _)| forbidden.contains(&name.as_str()))
        .collect();
    assert!(bad.is_empty(), "`{room}` imports what it must not: {bad:#?}");
}

#[test]
fn algo_does_no_io() {
    check(
        "algo",
        &[
            "server",
            "service",
            "store",
            "jobs",
            "policy",
            "report",
            "client",
            "config",
            "auth",
            "telemetry",
        ],
    );
}

#[test]
fn store_and_dataset_stay_below_the_domain() {
    check("store", &["algo", "jobs", "service", "server", "policy", "report"]);
    check(
        "dataset",
        &["algo", "env", "jobs", "service", "server", "policy", "report", "store"],
    );
}

#[test]
fn the_check_sees_imports() {
    // It must be able to fail: `service` does import `store`.
    assert!(imports("service").iter().any(|(n, _)| n == "store"));
}
