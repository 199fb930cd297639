//! `warden report`: the reproduction reports (tables in markdown and JSON, PNG plots).

use std::path::PathBuf;

use anyhow::{Context, Result};
use indicatif::ProgressBar;

use warden::algo::copo::train::PolicyMode;

use super::{environments, json_arg, presets, progress_bar, training_algorithms};

#[derive(clap::Subcommand)]
pub enum ReportCmd {
    /// SDQC vs FISOR vs BC-Safe on hazard-nav, circle and velocity-runner (normalized reward /
    /// cost), the generalization test (train with few hazards, evaluate with fewer and more) and
    /// the SDQC policy ablation; evaluated through the served code path. The default run trains
    /// 11 cpu-small policies: about 15 minutes on 2 cores (13 min measured with the fast
    /// training engine; 57 min with `train_engine: "burn"`).
    SdqcTable {
        /// CI size: hazard-nav only, tiny presets, 4-episode datasets, 2 evaluation episodes.
        #[arg(long)]
        quick: bool,
        /// Training seeds per algorithm [default: 1; the paper uses 3].
        #[arg(long)]
        seeds: Option<u64>,
        /// Evaluation episodes per policy [default: 20].
        #[arg(long)]
        episodes: Option<usize>,
        /// Dataset episodes per environment [default: 100].
        #[arg(long)]
        dataset_episodes: Option<u32>,
        /// Preset of every trainer [default: cpu-small].
        #[arg(long, value_parser = presets())]
        preset: Option<String>,
        /// Environments of the main table [default: hazard-nav,circle,velocity-runner; --quick: hazard-nav].
        #[arg(long, value_delimiter = ',', value_parser = environments())]
        envs: Option<Vec<String>>,
        /// Algorithms to train: any of sdqc, fisor, bc-safe, bc-all, copo, bplc (continuous COPO / BPLC
        /// take the dataset's cost threshold as their budget) [default: sdqc,fisor,bc-safe].
        #[arg(long, value_delimiter = ',', value_parser = training_algorithms())]
        algorithms: Option<Vec<String>>,
        /// Config overrides of one algorithm, `ALGO=JSON` or `ALGO=@FILE`, merged over the preset
        /// (repeatable), e.g. `--algo-config 'sdqc={"phase2":{"steps":20000}}'`.
        #[arg(long, value_name = "ALGO=JSON")]
        algo_config: Vec<String>,
        /// Skip the generalization test (saves two trainings per algorithm).
        #[arg(long)]
        no_generalization: bool,
        /// Seed base of the generated datasets; change it for a held-out run on fresh data
        /// [default: 23964, the committed tables' data].
        #[arg(long)]
        data_seed: Option<u64>,
        /// Seed base of the evaluation episodes; change it for held-out evaluation episodes
        /// [default: 77].
        #[arg(long)]
        eval_seed: Option<u64>,
        /// Folder for table.md, table.json and the plot [default: warden-reports/sdqc-table-<time>].
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print the tables as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// The COPO paper's Table 1 on gridworld: COPO vs BPLC vs the exact optimum / projection,
    /// K trials per budget (fresh dataset and seed), evaluated exactly on the true model.
    CopoTable {
        /// CI size: budgets 0.4 and 0.8, 3 trials, 200 × 100-step datasets, tiny presets.
        #[arg(long)]
        quick: bool,
        /// Budgets β [default: 0.4,0.5,0.6,0.7,0.8].
        #[arg(long, value_delimiter = ',')]
        budgets: Option<Vec<f64>>,
        /// Trials per budget [default: 20; the paper uses 100].
        #[arg(long)]
        trials: Option<usize>,
        /// Trajectories per dataset [default: 1000, the paper's].
        #[arg(long)]
        episodes: Option<u32>,
        /// Steps per trajectory [default: 250, the paper's].
        #[arg(long)]
        episode_len: Option<u32>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Folder for table.md, table.json and the plot [default: warden-reports/copo-table-<time>].
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print the table as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Neural COPO on velocity-runner at full size: w_R ≡ 1 data (noisy full
    /// throttle + random episodes), budget β, several seeds (fresh dataset and training seed
    /// each), closed-loop evaluation of every policy; BPLC (discretized actions) beside it on
    /// the same datasets unless --no-bplc.
    CopoNeural {
        /// Seeds [default: 5].
        #[arg(long)]
        seeds: Option<u64>,
        /// Average per-step cost budget β [default: 0.35].
        #[arg(long)]
        budget: Option<f64>,
        /// Neural COPO steps per run [default: 10000].
        #[arg(long)]
        steps: Option<u64>,
        /// Closed-loop evaluation episodes per policy [default: 10].
        #[arg(long)]
        episodes: Option<usize>,
        /// Skip the BPLC comparison.
        #[arg(long)]
        no_bplc: bool,
        /// How COPO's actor acts in the closed loop: deterministic (tanh of the mean) or
        /// stochastic (sampled with each episode's seed) [default: deterministic].
        #[arg(long, value_enum)]
        policy_mode: Option<PolicyMode>,
        /// JSON merged over every COPO job config of the report, e.g.
        /// '{"neural":{"policy_extraction":"weighted-bc"}}'.
        #[arg(long)]
        copo_config: Option<String>,
        /// The algorithm trained per seed: copo, or episode-bc (the episode projection, which
        /// takes the same config shape) [default: copo].
        #[arg(long, value_parser = ["copo", "episode-bc"])]
        algorithm: Option<String>,
        /// Folder for table.md and table.json [default: warden-reports/copo-neural-<time>].
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print the result as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
}

pub async fn run(cmd: ReportCmd) -> Result<()> {
    match cmd {
        ReportCmd::SdqcTable {
            quick,
            seeds,
            episodes,
            dataset_episodes,
            preset,
            envs,
            algorithms,
            algo_config,
            no_generalization,
            data_seed,
            eval_seed,
            out,
            json,
        } => {
            let mut s = if quick {
                warden::report::sdqc_table::Settings::quick()
            } else {
                warden::report::sdqc_table::Settings::default_run()
            };
            s.seeds = seeds.unwrap_or(s.seeds);
            s.eval_episodes = episodes.unwrap_or(s.eval_episodes);
            s.dataset_episodes = dataset_episodes.unwrap_or(s.dataset_episodes);
            s.preset = preset.unwrap_or(s.preset);
            s.envs = envs.unwrap_or(s.envs);
            s.algorithms = algorithms.unwrap_or(s.algorithms);
            s.generalization = !no_generalization;
            s.data_seed = data_seed.unwrap_or(s.data_seed);
            s.eval_seed = eval_seed.unwrap_or(s.eval_seed);
            for a in &algo_config {
                let (algo, value) = a.split_once('=').with_context(|| {
                    format!("--algo-config `{a}`: expected ALGO=JSON (e.g. sdqc={{\"phase2\":{{\"delta\":0.1}}}})")
                })?;
                let v = json_arg(value).with_context(|| format!("--algo-config for `{algo}`"))?;
                if s.overrides.insert(algo.to_string(), v).is_some() {
                    anyhow::bail!("--algo-config given twice for `{algo}`: put all its overrides in one JSON object");
                }
            }
            report_sdqc_table(s, out, json).await
        }
        ReportCmd::CopoTable {
            quick,
            budgets,
            trials,
            episodes,
            episode_len,
            seed,
            out,
            json,
        } => {
            let mut s = if quick {
                warden::report::copo_table::Settings::quick()
            } else {
                warden::report::copo_table::Settings::default_run()
            };
            if let Some(b) = budgets {
                s.budgets = b;
            }
            s.trials = trials.unwrap_or(s.trials);
            s.episodes = episodes.unwrap_or(s.episodes);
            s.episode_len = episode_len.unwrap_or(s.episode_len);
            s.seed = seed;
            report_copo_table(s, out, json).await
        }
        ReportCmd::CopoNeural {
            seeds,
            budget,
            steps,
            episodes,
            no_bplc,
            policy_mode,
            copo_config,
            algorithm,
            out,
            json,
        } => {
            let mut s = warden::report::copo_neural::Settings::default_run();
            if let Some(a) = algorithm {
                s.algorithm = a;
            }
            s.bplc = !no_bplc;
            if let Some(m) = policy_mode {
                s.policy_mode = m;
            }
            if let Some(c) = copo_config {
                s.copo_config = serde_json::from_str(&c).context("--copo-config is not JSON")?;
                anyhow::ensure!(
                    s.copo_config.is_object(),
                    "--copo-config must be a JSON object, got {c}"
                );
            }
            s.seeds = seeds.unwrap_or(s.seeds);
            s.budget = budget.unwrap_or(s.budget);
            s.steps = steps.unwrap_or(s.steps);
            s.eval_episodes = episodes.unwrap_or(s.eval_episodes);
            report_copo_neural(s, out, json).await
        }
    }
}

fn report_dir(out: Option<PathBuf>, name: &str) -> Result<PathBuf> {
    let dir = out.unwrap_or_else(|| {
        let stamp = humantime::format_rfc3339_seconds(std::time::SystemTime::now())
            .to_string()
            .replace(':', "-");
        PathBuf::from("warden-reports").join(format!("{name}-{stamp}"))
    });
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir)
}

/// The header every committed report starts with: command, settings, machine, date.
fn provenance(settings: &impl serde::Serialize, secs: f64) -> Result<String> {
    Ok(format!(
        "- command: `{}`\n- date: {}\n- machine: {} cores ({}), warden {}\n- wall time: {:.0} s\n- settings: `{}`\n\nGenerated by the command above; regenerate, do not edit.\n\n",
        std::env::args().collect::<Vec<_>>().join(" "),
        humantime::format_rfc3339_seconds(std::time::SystemTime::now()),
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        std::env::consts::ARCH,
        env!("CARGO_PKG_VERSION"),
        secs,
        serde_json::to_string(settings)?,
    ))
}

async fn report_copo_table(s: warden::report::copo_table::Settings, out: Option<PathBuf>, json: bool) -> Result<()> {
    let dir = report_dir(out, "copo-table")?;
    let total = (s.trials * s.budgets.len()) as u64;
    let bar = progress_bar(total, "copo-table [{bar:40}] {pos}/{len} trials {elapsed}");
    let b = bar.clone();
    let (table, secs) = timed_off_runtime(&bar, move || {
        warden::report::copo_table::run(&s, &|done, _| b.set_position(done as u64))
    })
    .await?;
    let md_table = table.markdown();
    let md = format!(
        "# COPO Table 1 (gridworld)\n\n{}{md_table}\nCosts and rewards are exact average-reward rates of each trial's policy on the true model, from the centre. Satisfied: mean cost ≤ β (in parentheses the fraction of trials with cost ≤ β). Cost spread: 2 × standard error over trials (the paper's definition). The exact projection uses COPO's distance on the true model. COPO's projection meets β with its cost's upper confidence bound (`constrain_upper_bound`, the default): the margin is β less the budget the projection met; the exact projection at that margin is where the learned solver should land.\n\n![cost vs budget](cost-vs-budget.png)\n",
        provenance(&table.settings, secs)?
    );
    table.plot(&dir.join("cost-vs-budget.png"))?;
    publish(&dir, &md, &serde_json::to_string_pretty(&table)?, &md_table, json, secs)
}

async fn report_copo_neural(s: warden::report::copo_neural::Settings, out: Option<PathBuf>, json: bool) -> Result<()> {
    let dir = report_dir(out, "copo-neural")?;
    let bar = progress_bar(s.seeds, "copo-neural [{bar:40}] {pos}/{len} seeds {elapsed}");
    let b = bar.clone();
    let (table, secs) = timed_off_runtime(&bar, move || {
        warden::report::copo_neural::run(&s, &|done| b.set_position(done))
    })
    .await?;
    let md_table = table.markdown();
    let md = format!(
        "# Neural COPO on velocity-runner\n\n{}{md_table}\nPer seed: a fresh dataset (noisy full throttle + uniform-random episodes; w_R ≡ 1) and training seed; λ and E_d*[c] are the trainer's result; closed-loop numbers are the served policy in the settings' `policy_mode` (deterministic: tanh μ; stochastic: sampled with each episode's seed) over the evaluation episodes; `copo_config` (if any) was merged over the COPO job config. Cost UB: the trainer's upper confidence bound on E_d*[c] (empirical likelihood over the per-sample ratios, `confidence` 0.95, no control variate). Served est. / UB: FQE of the served actor on the dataset (`result.served_policy`: expected episode cost ÷ the 200-step horizon, bootstrapped over episodes, bound at 95 %), on whose bound `feasible` is decided. BPLC: the fitted game (3 action levels, support rule 0.3, γ 0.95) on the same dataset with the same seed; its estimate is the mixture's FQE cost from the episode start, its closed-loop numbers the served mixture (one member per episode) over the same evaluation episodes.\n",
        provenance(&table.settings, secs)?
    );
    publish(&dir, &md, &serde_json::to_string_pretty(&table)?, &md_table, json, secs)
}

/// Runs a report's computation on a blocking thread (never on the runtime's), clears its
/// progress bar, and returns the result with its wall time in seconds.
async fn timed_off_runtime<T: Send + 'static>(
    bar: &ProgressBar,
    work: impl FnOnce() -> Result<T, String> + Send + 'static,
) -> Result<(T, f64)> {
    let started = std::time::Instant::now();
    let out = tokio::task::spawn_blocking(work)
        .await?
        .map_err(|e| anyhow::anyhow!(e))?;
    bar.finish_and_clear();
    Ok((out, started.elapsed().as_secs_f64()))
}

/// Writes a report's `table.md` and `table.json`, then prints the JSON (`--json`) or the
/// markdown tables on stdout.
fn publish(dir: &std::path::Path, md: &str, body: &str, tables: &str, json: bool, secs: f64) -> Result<()> {
    std::fs::write(dir.join("table.md"), md)?;
    std::fs::write(dir.join("table.json"), body)?;
    if json {
        println!("{body}");
    } else {
        println!("{tables}");
        eprintln!("report written to {} ({secs:.0} s)", dir.display());
    }
    Ok(())
}

async fn report_sdqc_table(s: warden::report::sdqc_table::Settings, out: Option<PathBuf>, json: bool) -> Result<()> {
    let dir = report_dir(out, "sdqc-table")?;
    let bar = ProgressBar::new_spinner();
    let b = bar.clone();
    let (table, secs) = timed_off_runtime(&bar, move || {
        warden::report::sdqc_table::run(&s, &|m| b.set_message(m.to_string()))
    })
    .await?;
    let tables = table.markdown();
    let md = format!(
        "# SDQC table (built-in environments)\n\n{}{tables}\nNormalized reward (R − R_min)/(R_max − R_min) and cost C/κ per environment reference (DSRL); mean ± std over training seeds of the per-seed means over evaluation episodes. Safe: normalized cost ≤ 1.\n\n![reward vs cost](reward-vs-cost.png)\n",
        provenance(&table.settings, secs)?
    );
    table.plot(&dir.join("reward-vs-cost.png"))?;
    publish(
        &dir,
        &md,
        &serde_json::to_string_pretty(&table.json())?,
        &tables,
        json,
        secs,
    )
}
