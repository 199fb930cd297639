//! `warden demo --quick` end to end: a real in-process server, real HTTP uploads, REST jobs,
//! gRPC ActStream episodes, and a report with a row per algorithm and real PNGs.

use std::process::Command;

#[test]
fn quick_demo_runs_end_to_end_and_writes_its_report() {
    let out = tempfile::tempdir().unwrap();
    let run = Command::new(env!("CARGO_BIN_EXE_warden"))
        .args(["demo", "--quick", "--out"])
        .arg(out.path())
        .env_remove("WARDEN_SERVER")
        .env_remove("WARDEN_TOKEN")
        .output()
        .expect("run warden demo");
    let stdout = String::from_utf8_lossy(&run.stdout);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        run.status.success(),
        "demo failed\nstdout:\n{stdout}\nstderr:\n{stderr}"
    );
    let dir = std::fs::read_dir(out.path())
        .unwrap()
        .filter_map(Result::ok)
        .find(|e| e.file_name().to_string_lossy().starts_with("demo-"))
        .expect("a demo-<time> folder")
        .path();
    assert!(
        stdout.contains(&dir.display().to_string()),
        "the folder is named at the end: {stdout}"
    );
    let md = std::fs::read_to_string(dir.join("report.md")).unwrap();
    for algo in ["copo", "bplc", "sdqc", "fisor", "bc-safe"] {
        assert!(md.contains(&format!("| {algo} |")), "row for {algo} in\n{md}");
    }
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("report.json")).unwrap()).unwrap();
    let rows = report["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 5);
    for r in rows {
        assert_eq!(r["episodes"], 3, "{r}");
        for k in ["normalized_reward", "normalized_cost", "mean_return", "mean_cost"] {
            assert!(r[k].as_f64().is_some_and(f64::is_finite), "{k} in {r}");
        }
        assert!(r["latency_ms"]["p50"].as_f64().unwrap() > 0.0);
    }
    // SDQC reports which branch it took on every step; the others report none.
    let sdqc = rows.iter().find(|r| r["algorithm"] == "sdqc").unwrap();
    let steps = total_steps(&sdqc["branch_counts"]);
    assert_eq!(steps, 3 * 300, "one branch per step of 3 hazard-nav episodes");
    assert!(
        rows.iter()
            .filter(|r| r["algorithm"] != "sdqc")
            .all(|r| r["branch_counts"].as_object().unwrap().is_empty())
    );
    // The datasets went through the server: the uploaded files are in the report folder.
    assert!(dir.join("gridworld.mcap").exists() && dir.join("hazard-nav.mcap").exists());
    let pngs: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "png"))
        .collect();
    assert!(pngs.len() >= 5, "{pngs:?}");
    for p in pngs {
        let bytes = std::fs::read(&p).unwrap();
        assert!(bytes.starts_with(b"\x89PNG") && bytes.len() > 5_000, "{}", p.display());
    }
}

#[test]
fn copo_table_report_prints_json_and_writes_table_and_plot() {
    let out = tempfile::tempdir().unwrap();
    let run = Command::new(env!("CARGO_BIN_EXE_warden"))
        .args(["report", "copo-table", "--quick", "--trials", "2", "--json", "--out"])
        .arg(out.path())
        .output()
        .expect("run warden report");
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{stderr}");
    let table: serde_json::Value = serde_json::from_slice(&run.stdout).expect("stdout is the JSON table");
    let rows = table["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2, "budgets 0.4 and 0.8");
    for r in rows {
        let beta = r["budget"].as_f64().unwrap();
        for algo in ["copo", "bplc"] {
            let c = &r[algo];
            assert_eq!(c["costs"].as_array().unwrap().len(), 2, "{algo}: one cost per trial");
            // Every trial keeps the budget on the true model (before COPO's projection met β
            // with its upper bound, it landed on either side of β: 70 % of trials at 0.4).
            for cost in c["costs"].as_array().unwrap() {
                assert!(cost.as_f64().unwrap() <= beta + 1e-3, "{algo} at β={beta}: {c}");
            }
        }
        // COPO lands on the exact projection at its margin, and the margin is taken only where
        // the budget binds (the unconstrained optimum costs 0.625).
        let (reward, at_margin) = (
            r["copo"]["mean_reward"].as_f64().unwrap(),
            r["projection_at_margin"][0].as_f64().unwrap(),
        );
        assert!((reward - at_margin).abs() < 0.02, "{r}");
        let margin = r["copo_margin"].as_f64().unwrap();
        assert!(if beta < 0.625 { margin > 1e-3 } else { margin == 0.0 }, "{r}");
        // The exact CMDP optimum: 0.75 + 0.4β up to the unconstrained 1.0.
        let want = f64::min(0.75 + 0.4 * beta, 1.0);
        assert!((r["optimum"][0].as_f64().unwrap() - want).abs() < 1e-6, "{r}");
    }
    let md = std::fs::read_to_string(out.path().join("table.md")).unwrap();
    assert!(
        md.contains("| 0.4 |") && md.contains("| 0.8 |") && md.contains("command:"),
        "{md}"
    );
    let png = std::fs::read(out.path().join("cost-vs-budget.png")).unwrap();
    assert!(png.starts_with(b"\x89PNG") && png.len() > 5_000);
}

#[test]
fn sdqc_table_report_has_main_generalization_and_ablation_tables() {
    let out = tempfile::tempdir().unwrap();
    let run = Command::new(env!("CARGO_BIN_EXE_warden"))
        .args(["report", "sdqc-table", "--quick", "--json", "--out"])
        .arg(out.path())
        .output()
        .expect("run warden report");
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let t: serde_json::Value = serde_json::from_slice(&run.stdout).expect("stdout is the JSON tables");
    let main = t["main"].as_array().unwrap();
    let algos: Vec<&str> = main.iter().map(|e| e["algorithm"].as_str().unwrap()).collect();
    assert_eq!(algos, ["sdqc", "fisor", "bc-safe"]);
    for e in main
        .iter()
        .chain(t["generalization"].as_array().unwrap())
        .chain(t["ablation"].as_array().unwrap())
    {
        let s = &e["score"];
        assert!(s["normalized_reward"].as_f64().unwrap().is_finite(), "{e}");
        assert!(s["normalized_cost"].as_f64().unwrap() >= 0.0, "{e}");
        assert!((0.0..=1.0).contains(&s["safe_fraction"].as_f64().unwrap()));
    }
    // Two evaluation hazard counts for each of SDQC and FISOR; every gate of the ablation.
    assert_eq!(t["generalization"].as_array().unwrap().len(), 4);
    let gates: Vec<&str> = t["ablation"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["variant"].as_str().unwrap())
        .collect();
    assert_eq!(
        gates,
        ["all", "reward+cost", "tradeoff+cost", "reward", "tradeoff", "cost"]
    );
    // The training data is scored too: the quick run's four hazard-nav episodes.
    assert_eq!(t["data"][0]["env"], "hazard-nav");
    assert_eq!(t["data"][0]["episodes"], 4);
    assert!(t["data"][0]["normalized_reward"].as_f64().unwrap().is_finite());
    // The full gate is the main table's SDQC entry (same policy, same evaluation seeds).
    assert_eq!(t["ablation"][0]["score"], main[0]["score"]);
    let md = std::fs::read_to_string(out.path().join("table.md")).unwrap();
    assert!(
        md.contains("### Generalization") && md.contains("### Behaviour data") && md.contains("| hazard-nav | sdqc |"),
        "{md}"
    );
    let png = std::fs::read(out.path().join("reward-vs-cost.png")).unwrap();
    assert!(png.starts_with(b"\x89PNG") && png.len() > 5_000);
}

/// The steps of SDQC's `branch_counts` ({"REWARD": n, …}), summed over branches.
fn total_steps(counts: &serde_json::Value) -> u64 {
    counts.as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum()
}

#[test]
fn sdqc_table_report_takes_algorithms_and_config_overrides() {
    let out = tempfile::tempdir().unwrap();
    let run = Command::new(env!("CARGO_BIN_EXE_warden"))
        .args([
            "report",
            "sdqc-table",
            "--quick",
            "--json",
            "--algorithms",
            "sdqc",
            "--seeds",
            "2",
            "--no-generalization",
            "--algo-config",
            r#"sdqc={"phase2":{"steps":40},"candidates":3}"#,
            "--out",
        ])
        .arg(out.path())
        .output()
        .expect("run warden report");
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let t: serde_json::Value = serde_json::from_slice(&run.stdout).expect("stdout is the JSON tables");
    assert_eq!(t["main"].as_array().unwrap().len(), 1);
    assert!(t["generalization"].as_array().unwrap().is_empty());
    assert_eq!(t["settings"]["overrides"]["sdqc"]["phase2"]["steps"], 40);
    let per_seed = t["main"][0]["per_seed"].as_array().unwrap();
    assert_eq!(per_seed.len(), 2);
    for (k, r) in per_seed.iter().enumerate() {
        assert_eq!(r["seed"], k as u64);
        // The routing of the dataset's states is a partition; closed-loop steps were counted.
        let g = &r["routing_on_data"];
        let sum: f64 = ["reward", "tradeoff", "cost"]
            .iter()
            .map(|b| g[b].as_f64().unwrap())
            .sum();
        assert!((sum - 1.0).abs() < 1e-9, "{g}");
        let steps = total_steps(&r["branch_counts"]);
        assert!(steps > 0, "{r}");
        // The cost attributed to the branches is all of the episodes' cost.
        let costs: Vec<f64> = r["episode_costs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c.as_f64().unwrap())
            .collect();
        let by_branch: f64 = r["branch_costs"]
            .as_object()
            .unwrap()
            .values()
            .map(|c| c.as_f64().unwrap())
            .sum();
        let mean = costs.iter().sum::<f64>() / costs.len() as f64;
        assert!(
            (by_branch - mean).abs() < 1e-9,
            "branch costs {by_branch} against mean cost {mean}: {r}"
        );
        // The same policy under each rule for the candidate filter; its own rule is the main
        // evaluation.
        let rules = r["safe_choices"].as_object().unwrap();
        let names: Vec<&str> = rules.keys().map(String::as_str).collect();
        assert_eq!(
            names,
            ["borderline", "feasible-tradeoff", "max-reward", "min-cost", "sample"],
            "{r}"
        );
        assert_eq!(rules["sample"][1], r["normalized_cost"], "{r}");
        assert_eq!(rules["min-cost"], r["min_cost_filter"], "{r}");
        // The training's representation probe rides along: hazard-nav's 34 observation dims.
        assert_eq!(
            r["representation_probe"]["z_r"]["r2"].as_array().map(Vec::len),
            Some(34),
            "{r}"
        );
    }
    // The two seeds train different policies.
    assert_ne!(per_seed[0]["routing_on_data"], per_seed[1]["routing_on_data"]);
    let md = std::fs::read_to_string(out.path().join("table.md")).unwrap();
    assert!(
        md.contains("### Per seed: scores and routing")
            && md.contains("| hazard-nav | sdqc | 1 |")
            && md.contains("z_r goal ")
            && md.contains("action from s "),
        "{md}"
    );

    // Bad overrides fail before any training, naming the key.
    for (arg, expected) in [
        (r#"sdqc={"phase2":{"stepz":40}}"#, "stepz"),
        (r#"fisor={"steps":40}"#, "fisor"),
        ("sdqc", "ALGO=JSON"),
    ] {
        let run = Command::new(env!("CARGO_BIN_EXE_warden"))
            .args([
                "report",
                "sdqc-table",
                "--quick",
                "--algorithms",
                "sdqc",
                "--algo-config",
                arg,
                "--out",
            ])
            .arg(out.path().join("bad"))
            .output()
            .expect("run warden report");
        let err = String::from_utf8_lossy(&run.stderr);
        assert!(!run.status.success() && err.contains(expected), "{arg}: {err}");
    }
    // One algorithm's overrides go in one object: a second flag for it is refused, not dropped.
    let run = Command::new(env!("CARGO_BIN_EXE_warden"))
        .args(["report", "sdqc-table", "--quick", "--algorithms", "sdqc"])
        .args([
            "--algo-config",
            r#"sdqc={"tau":0.01}"#,
            "--algo-config",
            r#"sdqc={"gamma":0.9}"#,
        ])
        .arg("--out")
        .arg(out.path().join("twice"))
        .output()
        .expect("run warden report");
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success() && err.contains("given twice for `sdqc`"), "{err}");
}

#[test]
fn bench_act_prints_latency_and_throughput_as_json() {
    let run = Command::new(env!("CARGO_BIN_EXE_warden"))
        .args([
            "bench",
            "act",
            "--algorithms",
            "fisor,sdqc",
            "--presets",
            "tiny",
            "--calls",
            "20",
            "--stream-steps",
            "5",
            "--json",
        ])
        .output()
        .expect("run warden bench act");
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let v: serde_json::Value = serde_json::from_slice(&run.stdout).expect("stdout is JSON");
    let rows = v.as_array().unwrap();
    assert_eq!(rows.len(), 2);
    for r in rows {
        assert_eq!(r["candidates"], 16, "{r}");
        for k in ["in_process", "grpc_unary", "grpc_stream"] {
            assert_eq!(r[k]["calls"], 20, "{k}: {r}");
            let (p50, p99) = (r[k]["p50_ms"].as_f64().unwrap(), r[k]["p99_ms"].as_f64().unwrap());
            assert!(p50 > 0.0 && p99 >= p50, "{k}: {r}");
        }
        let streams: Vec<u64> = r["throughput"]
            .as_array()
            .unwrap()
            .iter()
            .map(|t| t[0].as_u64().unwrap())
            .collect();
        assert_eq!(streams, [1, 4, 16, 64]);
        assert!(
            r["throughput"]
                .as_array()
                .unwrap()
                .iter()
                .all(|t| t[1].as_f64().unwrap() > 0.0)
        );
    }
}
