//! The `warden` binary as users run it: `serve` on ephemeral ports, `dataset upload/list/
//! inspect` against it, bad configuration, and a clean exit on SIGTERM.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

use crate::common::*;
use warden::dataset::write::Layout;

const BIN: &str = env!("CARGO_BIN_EXE_warden");

#[test]
fn serve_upload_list_inspect_and_sigterm() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let mut server = Command::new(BIN)
        .args([
            "serve",
            "--rest-addr",
            "127.0.0.1:0",
            "--grpc-addr",
            "127.0.0.1:0",
            "--log-format",
            "json",
            "--data-dir",
        ])
        .arg(&data)
        .env_remove("RUST_LOG")
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(server.stderr.take().unwrap()).lines();
    // The chosen addresses are logged once the listeners are bound.
    let (rest, grpc) = loop {
        let line = lines.next().expect("server exited before serving").unwrap();
        if let Ok(v) = serde_json::from_str::<serde_json::Value>(&line)
            && v["message"] == "warden serving"
        {
            break (
                v["rest"].as_str().unwrap().to_string(),
                v["grpc"].as_str().unwrap().to_string(),
            );
        }
    };
    // Keep draining stderr so the server never blocks on a full pipe.
    let drain = std::thread::spawn(move || lines.map_while(Result::ok).collect::<Vec<_>>());
    assert!(grpc.starts_with("127.0.0.1:"));
    let token = std::fs::read_to_string(data.join("admin.token")).unwrap();
    assert!(token.trim().starts_with("wdn_"));

    let file = dir.path().join("walk.mcap");
    std::fs::write(
        &file,
        mcap_bytes(
            &transitions(3, 8, 2, 1),
            &declared(box_space(2), box_space(1)),
            Layout::default(),
        ),
    )
    .unwrap();
    let url = format!("http://{rest}");

    let up = Command::new(BIN)
        .args(["dataset", "upload"])
        .arg(&file)
        .args(["--server", &url, "--data-dir"])
        .arg(&data)
        .env_remove("WARDEN_TOKEN")
        .output()
        .unwrap();
    assert!(up.status.success(), "{}", String::from_utf8_lossy(&up.stderr));
    let record: serde_json::Value = serde_json::from_slice(&up.stdout).unwrap();
    assert_eq!(record["name"], "walk");
    assert_eq!(record["transitions"], 24);

    let list = Command::new(BIN)
        .args(["dataset", "list", "--json", "--server", &url, "--token", token.trim()])
        .output()
        .unwrap();
    assert!(list.status.success(), "{}", String::from_utf8_lossy(&list.stderr));
    let all: serde_json::Value = serde_json::from_slice(&list.stdout).unwrap();
    assert_eq!(all[0]["id"], record["id"]);

    // Train on it: submit and watch to the end from the CLI.
    let job = Command::new(BIN)
        .args([
            "job",
            "submit",
            "--algorithm",
            "bc-all",
            "--algo-config",
            r#"{"preset":"tiny","steps":60}"#,
            "--watch",
        ])
        .args([
            "--dataset",
            record["id"].as_str().unwrap(),
            "--server",
            &url,
            "--token",
            token.trim(),
        ])
        .output()
        .unwrap();
    assert!(job.status.success(), "{}", String::from_utf8_lossy(&job.stderr));
    let out = String::from_utf8_lossy(&job.stdout);
    assert!(out.contains("\"succeeded\""), "{out}");
    let jobs = Command::new(BIN)
        .args(["job", "list", "--json", "--server", &url, "--token", token.trim()])
        .output()
        .unwrap();
    let jobs: serde_json::Value = serde_json::from_slice(&jobs.stdout).unwrap();
    assert_eq!(jobs[0]["state"], "succeeded");

    // A wrong token is refused with the server's message.
    let bad = Command::new(BIN)
        .args(["dataset", "list", "--server", &url, "--token", "wdn_wrong"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("401"));

    let inspect = Command::new(BIN)
        .args(["dataset", "inspect", "--json"])
        .arg(&file)
        .output()
        .unwrap();
    assert!(inspect.status.success());
    let ins: serde_json::Value = serde_json::from_slice(&inspect.stdout).unwrap();
    assert_eq!(ins["content_hash"], record["content_hash"]);

    let term = Command::new("kill")
        .args(["-TERM", &server.id().to_string()])
        .status()
        .unwrap();
    assert!(term.success());
    let status = server.wait().unwrap();
    assert!(status.success(), "serve should exit 0 on SIGTERM, got {status:?}");
    let logs = drain.join().unwrap().join("\n");
    assert!(logs.contains("SIGTERM received"), "{logs}");
}

#[test]
fn inspect_reports_contract_violations() {
    let dir = tempfile::tempdir().unwrap();
    let mut ts = transitions(2, 4, 2, 1);
    ts[5].cost = -1.0;
    let file = dir.path().join("bad.mcap");
    std::fs::write(
        &file,
        mcap_bytes(&ts, &declared(box_space(2), box_space(1)), Layout::default()),
    )
    .unwrap();
    let out = Command::new(BIN)
        .args(["dataset", "inspect"])
        .arg(&file)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("message 5") && err.contains("`cost`"), "{err}");
}

#[test]
fn invalid_config_fails_at_start_naming_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(BIN)
        .args(["serve", "--data-dir"])
        .arg(dir.path())
        .env("WARDEN__DATASETS__MAX_UPLOAD_BYTES", "lots")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr).to_lowercase();
    assert!(err.contains("max_upload_bytes"), "{err}");

    let cfg = dir.path().join("w.toml");
    std::fs::write(&cfg, "[auth]\nenabld = false\n").unwrap();
    let out = Command::new(BIN)
        .args(["serve", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("enabld"));
}

#[test]
fn copo_neural_report_refuses_bad_copo_config() {
    let dir = tempfile::tempdir().unwrap();
    let run = |cfg: &str| {
        Command::new(BIN)
            .args([
                "report",
                "copo-neural",
                "--seeds",
                "1",
                "--no-bplc",
                "--copo-config",
                cfg,
                "--out",
            ])
            .arg(dir.path().join("r"))
            .output()
            .unwrap()
    };
    let out = run("[1]");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("must be a JSON object"));
    // A key the COPO config does not have is named before any training starts.
    let out = run(r#"{"neural": {"extraction": "weighted-bc"}}"#);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("extraction"), "{err}");
}

#[test]
fn token_commands_manage_the_local_database() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(BIN)
        .args([
            "token",
            "create",
            "--scope",
            "read,infer",
            "--name",
            "robot",
            "--data-dir",
        ])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let secret = String::from_utf8_lossy(&out.stdout).trim().to_string();
    assert!(secret.starts_with("wdn_"));
    let out = Command::new(BIN)
        .args(["token", "list", "--data-dir"])
        .arg(dir.path())
        .output()
        .unwrap();
    let listing = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(listing.contains("robot") && listing.contains("read,infer") && !listing.contains(&secret));
    let id = listing
        .lines()
        .nth(1)
        .unwrap()
        .split_whitespace()
        .next()
        .unwrap()
        .to_string();
    let out = Command::new(BIN)
        .args(["token", "revoke", &id, "--data-dir"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(out.status.success());
    let out = Command::new(BIN)
        .args(["token", "revoke", &id, "--data-dir"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(!out.status.success(), "revoking twice is an error");
    let bad = Command::new(BIN)
        .args(["token", "create", "--scope", "superuser", "--data-dir"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("superuser"));
}

#[test]
fn dataset_generate_writes_a_valid_deterministic_file() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.mcap");
    let b = dir.path().join("b.mcap");
    for out in [&a, &b] {
        let o = Command::new(BIN)
            .args([
                "dataset",
                "generate",
                "hazard-nav",
                "--episodes",
                "5",
                "--seed",
                "3",
                "--env-arg",
                "hazards=9",
                "--out",
            ])
            .arg(out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert!(String::from_utf8_lossy(&o.stderr).contains("1500 transitions"));
    }
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    let ins = Command::new(BIN)
        .args(["dataset", "inspect", "--json"])
        .arg(&a)
        .output()
        .unwrap();
    let v: serde_json::Value = serde_json::from_slice(&ins.stdout).unwrap();
    assert_eq!(v["transitions"], 1500);
    assert!(v["env"].as_str().unwrap().contains("\"hazards\":9"));

    let bad = Command::new(BIN)
        .args(["dataset", "generate", "hazard-nav", "--env-arg", "hazard=9", "--out"])
        .arg(dir.path().join("c.mcap"))
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("`hazard`"));
    assert!(!dir.path().join("c.mcap").exists());
}

#[test]
fn closed_choices_are_listed_and_checked_and_completions_print() {
    // A misspelt algorithm is refused by the parser, which names the choices (from the
    // trainer registry, so a new algorithm appears here by itself).
    let bad = Command::new(BIN)
        .args(["train", "--algorithm", "sdqx", "--dataset", "d.mcap", "--out", "o"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    for name in warden::algo::registry::TRAINING {
        assert!(err.contains(name), "{name} missing from: {err}");
    }
    let help = Command::new(BIN).args(["job", "list", "--help"]).output().unwrap();
    let help = String::from_utf8_lossy(&help.stdout);
    assert!(
        help.contains("queued") && help.contains("cancelled") && help.contains("eval"),
        "{help}"
    );
    let bench = Command::new(BIN)
        .args(["bench", "train", "--algorithm", "sdqc", "--backend", "gpu"])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&bench.stderr).contains("both"));

    for shell in ["bash", "zsh", "fish"] {
        let c = Command::new(BIN).args(["completions", shell]).output().unwrap();
        assert!(c.status.success(), "{shell}");
        let script = String::from_utf8_lossy(&c.stdout);
        // The script completes the subcommands and a value set.
        assert!(
            script.contains("dataset") && script.contains("hazard-nav"),
            "{shell}: {script:.300}"
        );
    }
}
