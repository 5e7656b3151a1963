//! Finding and reading run directories. A run is any directory holding a
//! `config.toml`; its configuration is read as a plain TOML table (not
//! through `macacc::config`) so that reports keep working while the
//! configuration layout changes: every value is looked up under each of the
//! names it has had (`env.scenario` or `cacc.scenario`, ...).

use anyhow::{Context, Result, bail};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The consensus step size MACACC uses when the configuration leaves
/// `consensus.eps_c` out (docs/model.md section 6).
pub fn default_eps_c(scenario: &str) -> Option<f64> {
    match scenario {
        "catchup" => Some(1e-3),
        "slowdown" => Some(1e-4),
        _ => None,
    }
}

/// What a run is, read from its `config.toml`.
#[derive(Debug, Clone, PartialEq)]
pub struct RunConfig {
    /// `cacc`, `atsc`, ...
    pub environment: String,
    /// The CLI algorithm name (`macacc`, `ia2c`, ...).
    pub algorithm: String,
    pub scenario: String,
    /// Platoon size (None for environments without vehicles).
    pub vehicles: Option<usize>,
    pub seed: u64,
    /// QMACACC(n) levels; 0 is full precision.
    pub quantize: u32,
    /// MACACC's consensus step (None for algorithms without one).
    pub eps_c: Option<f64>,
    /// Settings beyond the paper's that make a different cell of a study
    /// (the reference switches, a critic learning rate, a learning-rate
    /// schedule, fixed quantizer ranges), as a short tag; empty for none.
    pub variant: String,
}

impl RunConfig {
    /// The name the paper gives the algorithm, QMACACC(n) included.
    pub fn label(&self) -> String {
        algorithm_label(&self.algorithm, self.quantize)
    }

    /// [`RunConfig::label`] with the variant, e.g. `MACACC [ref]`: what
    /// tells a group apart in the tables.
    pub fn full_label(&self) -> String {
        if self.variant.is_empty() {
            self.label()
        } else {
            format!("{} [{}]", self.label(), self.variant)
        }
    }
}

/// The reference switches (`reference.<key>`) and their tags in a study
/// variant; all four on are tagged [`ALL_SWITCHES_TAG`].
pub const SWITCH_TAGS: [(&str, &str); 4] = [
    ("global_clip", "clip"),
    ("sequential_consensus", "seq"),
    ("rollout_value", "rollout"),
    ("quantizer", "refquant"),
];

/// The variant tag of a run with every reference switch on.
pub const ALL_SWITCHES_TAG: &str = "ref";

/// The tag of the settings that make a run a study variant (see
/// [`RunConfig::variant`]).
fn variant(t: &toml::Table) -> Result<String> {
    let mut tags = Vec::new();
    let switch = |k: &str| -> Result<bool> {
        match lookup(t, &format!("reference.{k}")) {
            Some(v) => v
                .as_bool()
                .with_context(|| format!("`reference.{k}` must be true or false")),
            None => Ok(false),
        }
    };
    let names = SWITCH_TAGS;
    let on: Vec<&str> = names
        .iter()
        .map(|(k, tag)| switch(k).map(|b| b.then_some(*tag)))
        .collect::<Result<Vec<_>>>()?
        .into_iter()
        .flatten()
        .collect();
    if on.len() == names.len() {
        tags.push(ALL_SWITCHES_TAG.to_string());
    } else {
        tags.extend(on.iter().map(|s| s.to_string()));
    }
    let number = |k: &str| -> Result<Option<f64>> {
        match lookup(t, k) {
            Some(v) => Ok(Some(
                v.as_float()
                    .or_else(|| v.as_integer().map(|i| i as f64))
                    .with_context(|| format!("`{k}` must be a number"))?,
            )),
            None => Ok(None),
        }
    };
    if let Some(lr) = number("train.critic_lr")? {
        tags.push(format!("critic lr {lr:e}"));
    }
    if let Some(v) = lookup(t, "train.lr_decay") {
        let d = v.as_str().context("`train.lr_decay` must be a string")?;
        if d != "constant" {
            tags.push(format!("lr {d}"));
        }
    }
    if let Some(v) = lookup(t, "consensus.ranges") {
        let rs = v
            .as_array()
            .context("`consensus.ranges` must be an array")?;
        let rs: Vec<String> = rs.iter().map(|r| r.to_string()).collect();
        tags.push(format!("ranges {}", rs.join(" ")));
    }
    if let Some(v) = lookup(t, "channel") {
        let c: crate::comm::channel::ChannelConfig = v
            .clone()
            .try_into()
            .context("`channel` is not a valid [channel] table")?;
        if !c.is_default() {
            tags.push(format!("channel {}", c.describe()));
        }
    }
    Ok(tags.join(", "))
}

/// The paper's name of an algorithm (unknown names are kept as written).
pub fn algorithm_label(algorithm: &str, quantize: u32) -> String {
    match algorithm.parse::<crate::algo::Algorithm>() {
        Ok(a) => a.paper_name(quantize),
        Err(_) => algorithm.to_string(),
    }
}

/// Look a dotted key up in a TOML table.
fn lookup<'a>(t: &'a toml::Table, key: &str) -> Option<&'a toml::Value> {
    let mut parts = key.split('.');
    let mut v = t.get(parts.next()?)?;
    for p in parts {
        v = v.as_table()?.get(p)?;
    }
    Some(v)
}

/// The first of `keys` present in `t`.
fn first<'a>(t: &'a toml::Table, keys: &[String]) -> Option<(&'a toml::Value, String)> {
    keys.iter()
        .find_map(|k| lookup(t, k).map(|v| (v, k.clone())))
}

/// Classify a run from the text of its `config.toml`.
pub fn parse_config(text: &str) -> Result<RunConfig> {
    let t: toml::Table = text.parse().context("config.toml is not valid TOML")?;
    let environment = match lookup(&t, "environment") {
        Some(v) => v
            .as_str()
            .context("`environment` must be a string (\"cacc\" or \"atsc\")")?
            .to_string(),
        None => "cacc".to_string(),
    };
    // The environment's own table: [cacc] / [atsc] in the new layout;
    // [env] is the platoon's (a traffic-grid run's config.toml has one
    // too, holding the unused platoon defaults).
    let env_keys = |field: &str| {
        let mut keys = vec![format!("{environment}.{field}")];
        if environment == "cacc" {
            keys.push(format!("env.{field}"));
        }
        keys
    };
    let scenario = match first(&t, &env_keys("scenario")) {
        Some((v, k)) => v
            .as_str()
            .with_context(|| format!("`{k}` must be a string"))?
            .to_string(),
        None if environment != "cacc" => environment.clone(),
        None => bail!("no scenario: neither `cacc.scenario` nor `env.scenario` is set"),
    };
    let vehicles = match first(&t, &env_keys("vehicles")) {
        Some((v, k)) => Some(
            v.as_integer()
                .and_then(|n| usize::try_from(n).ok())
                .with_context(|| format!("`{k}` must be a non-negative integer"))?,
        ),
        None => None,
    };
    let algorithm = match first(&t, &["train.algorithm".into(), "algorithm".into()]) {
        Some((v, k)) => v
            .as_str()
            .with_context(|| format!("`{k}` must be a string"))?
            .to_string(),
        None => bail!("no algorithm: `train.algorithm` is not set"),
    };
    let seed = match first(&t, &["train.seed".into(), "seed".into()]) {
        Some((v, k)) => v
            .as_integer()
            .and_then(|n| u64::try_from(n).ok())
            .with_context(|| format!("`{k}` must be a non-negative integer"))?,
        None => bail!("no seed: `train.seed` is not set"),
    };
    let quantize = match lookup(&t, "consensus.quantize") {
        Some(v) => v
            .as_integer()
            .and_then(|n| u32::try_from(n).ok())
            .context("`consensus.quantize` must be a non-negative integer")?,
        None => 0,
    };
    // eps_c only means something for an algorithm with a step size
    // (MACACC); other algorithms group
    // without it so that an eps_c in their files does not split them.
    let takes_step = algorithm
        .parse::<crate::algo::Algorithm>()
        .is_ok_and(|a| a.has_step_size());
    let eps_c = if takes_step {
        match lookup(&t, "consensus.eps_c") {
            Some(v) => Some(
                v.as_float()
                    .or_else(|| v.as_integer().map(|i| i as f64))
                    .context("`consensus.eps_c` must be a number")?,
            ),
            None => default_eps_c(&scenario),
        }
    } else {
        None
    };
    Ok(RunConfig {
        environment,
        algorithm,
        scenario,
        vehicles,
        seed,
        quantize,
        eps_c,
        variant: variant(&t)?,
    })
}

/// One row of `train.csv` (the columns the report uses).
#[derive(Debug, Clone, Deserialize)]
pub struct CurvePoint {
    pub step: u64,
    pub reward: f64,
    /// Whether that test episode collided (1) or not (0); absent in
    /// curves written without the column.
    #[serde(default)]
    pub test_collided: Option<u8>,
}

/// Summary and episodes of an `eval*.json` file.
#[derive(Debug, Clone, Deserialize)]
pub struct Eval {
    pub summary: EvalSummary,
    #[serde(default)]
    pub episodes: Vec<EvalEpisode>,
    /// The V2V channel the evaluation ran over (absent: the run's own).
    #[serde(default)]
    pub channel: Option<crate::comm::channel::ChannelConfig>,
}

/// The table row of an evaluation (the platoon's or the traffic grid's
/// fields; those of the other environment are absent).
#[derive(Debug, Clone, Deserialize)]
pub struct EvalSummary {
    pub reward: f64,
    pub episodes: usize,
    #[serde(default)]
    pub avg_headway: Option<f64>,
    #[serde(default)]
    pub avg_velocity: Option<f64>,
    #[serde(default)]
    pub collisions: usize,
    /// Traffic grid: average queue per lane entry [vehicles].
    #[serde(default)]
    pub avg_queue: Option<f64>,
    /// Traffic grid: average intersection waiting time [s].
    #[serde(default)]
    pub avg_wait_s: Option<f64>,
    /// Traffic grid: average trip delay [s].
    #[serde(default)]
    pub avg_trip_delay_s: Option<f64>,
    /// Traffic grid: arrived vehicles per episode.
    #[serde(default)]
    pub arrived: Option<f64>,
    /// Traffic grid: actions sampled (the reference's evaluation).
    #[serde(default)]
    pub sampled: Option<bool>,
    /// The platoon: string stability, safety and comfort (absent in
    /// evaluations made before they were measured).
    #[serde(default)]
    pub measures: Option<crate::eval::measures::MeasuresSummary>,
}

/// One evaluation episode.
#[derive(Debug, Clone, Deserialize)]
pub struct EvalEpisode {
    pub seed: u64,
    pub reward: f64,
    #[serde(default)]
    pub collided: bool,
}

/// Communication cost of a run, read from `comm.json`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Comm {
    /// Bits per consensus parameter actually sent (0 when none was sent).
    pub bits_per_parameter: f64,
    /// Fraction of the 32-bit full-precision bits.
    pub fraction_of_full_precision: f64,
    /// Parameter (consensus) bytes per agent per environment step.
    pub param_bytes_per_agent_step: f64,
    /// Per-step message bytes per agent per environment step.
    pub step_bytes_per_agent_step: f64,
    /// All bytes per agent per environment step.
    pub total_bytes_per_agent_step: f64,
    /// Mean over directed links of the bytes per environment step.
    pub bytes_per_link_step: f64,
    /// Whether any parameter was sent (consensus algorithms).
    pub sends_parameters: bool,
}

fn num(v: &serde_json::Value, key: &str) -> Result<f64> {
    v.get(key)
        .and_then(|x| x.as_f64())
        .with_context(|| format!("`{key}` is missing or not a number"))
}

/// Read the communication accounting from the text of `comm.json`
/// (the layout of `macacc::train::CommFile`).
pub fn parse_comm(text: &str) -> Result<Comm> {
    let v: serde_json::Value = serde_json::from_str(text).context("not valid JSON")?;
    let sm = v
        .get("step_messages")
        .context("`step_messages` is missing")?;
    let env_steps = num(sm, "env_steps")?;
    let agents = v
        .get("per_agent")
        .and_then(|a| a.as_array())
        .map(|a| a.len())
        .unwrap_or(0);
    let param_bytes = num(&v, "total_bytes")?;
    let step_bytes = num(sm, "forward_bytes")? + num(sm, "gradient_bytes")?;
    // Parameter bytes per link, keyed by (from, to), plus the step bytes of
    // the same link.
    let mut links: BTreeMap<(u64, u64), f64> = BTreeMap::new();
    let pair = |l: &serde_json::Value| -> Option<(u64, u64)> {
        Some((l.get("from")?.as_u64()?, l.get("to")?.as_u64()?))
    };
    for l in v
        .get("per_link")
        .and_then(|a| a.as_array())
        .into_iter()
        .flatten()
    {
        if let Some(k) = pair(l) {
            *links.entry(k).or_default() += l.get("bytes").and_then(|b| b.as_f64()).unwrap_or(0.0);
        }
    }
    for l in sm
        .get("per_link")
        .and_then(|a| a.as_array())
        .into_iter()
        .flatten()
    {
        if let Some(k) = pair(l) {
            let b = ["forward_bytes", "gradient_bytes"]
                .iter()
                .filter_map(|f| l.get(*f).and_then(|b| b.as_f64()))
                .sum::<f64>();
            *links.entry(k).or_default() += b;
        }
    }
    let per = |x: f64, d: f64| if d > 0.0 { x / d } else { 0.0 };
    let n_agents = if agents > 0 {
        agents
    } else {
        // Runs without parameter messages still list the step links; the
        // agents are the distinct link ends.
        let mut ends: Vec<u64> = links.keys().flat_map(|&(a, b)| [a, b]).collect();
        ends.sort_unstable();
        ends.dedup();
        ends.len()
    } as f64;
    Ok(Comm {
        bits_per_parameter: num(&v, "bits_per_parameter")?,
        fraction_of_full_precision: num(&v, "fraction_of_full_precision").unwrap_or(0.0),
        param_bytes_per_agent_step: per(param_bytes, n_agents * env_steps),
        step_bytes_per_agent_step: per(step_bytes, n_agents * env_steps),
        total_bytes_per_agent_step: per(param_bytes + step_bytes, n_agents * env_steps),
        bytes_per_link_step: per(links.values().sum::<f64>(), links.len() as f64 * env_steps),
        sends_parameters: num(&v, "parameters_sent").unwrap_or(0.0) > 0.0,
    })
}

/// Everything the report knows about one run.
#[derive(Debug, Clone)]
pub struct Run {
    pub dir: PathBuf,
    pub config: RunConfig,
    /// The training curve (test reward after each episode).
    pub curve: Vec<CurvePoint>,
    /// Evaluations by name (`test`, `unseen`, ...).
    pub evals: BTreeMap<String, Eval>,
    pub comm: Option<Comm>,
    /// Wall seconds of training up to the last checkpoint over all
    /// attempts (`timing.json`), else from a sweep's `sweep-state.json`
    /// (attempts that ended in a recorded way); None when neither has it.
    pub train_seconds: Option<f64>,
    /// The step `timing.json` began counting at: 0 when it counted every
    /// attempt; > 0 for a run begun before timing files, whose time then
    /// covers only the steps from here (a lower bound: the larger of it and
    /// the sweep's state is taken).
    pub train_from_step: u64,
    /// Read from a run archive (`macacc archive`), not a live run directory.
    pub archived: bool,
}

/// What loading found: the runs, and notes on what was skipped.
#[derive(Debug, Default)]
pub struct Loaded {
    pub runs: Vec<Run>,
    pub notes: Vec<String>,
}

/// Every directory under `root` (itself included) holding a `config.toml`,
/// sorted, so the report does not depend on directory listing order.
pub(super) fn find_run_dirs(root: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    // Any config.toml, a FIFO or device too: loading it then says why
    // it is skipped instead of passing over it in silence.
    if root.join("config.toml").exists() {
        out.push(root.to_path_buf());
    }
    let mut subdirs = Vec::new();
    for entry in
        std::fs::read_dir(root).with_context(|| format!("cannot list {}", root.display()))?
    {
        let entry = entry.with_context(|| format!("cannot list {}", root.display()))?;
        // file_type does not follow symbolic links, so a link cycle
        // cannot make the walk loop.
        if entry.file_type().map(|t| t.is_dir()).unwrap_or(false) {
            subdirs.push(entry.path());
        }
    }
    subdirs.sort();
    for d in subdirs {
        find_run_dirs(&d, out)?;
    }
    Ok(())
}

fn rel(root: &Path, p: &Path) -> String {
    p.strip_prefix(root)
        .ok()
        .filter(|r| !r.as_os_str().is_empty())
        .unwrap_or(p)
        .display()
        .to_string()
}

pub use super::files::{CONFIG_LIMIT, CURVE_LIMIT, JSON_LIMIT};

/// `dir/file` as text, bounded ([`crate::io::read_bounded`]).
fn read_text(dir: &Path, file: &str, limit: u64) -> Result<String> {
    let bytes = crate::io::read_bounded(&dir.join(file), limit)?;
    String::from_utf8(bytes).with_context(|| format!("{file} is not UTF-8"))
}

/// Refuse a configuration `train` would refuse (`vehicles = 0`, a
/// negative learning rate, ...): such a run cannot have been trained, so
/// its files are not what they claim. Files in a layout the current
/// configuration does not read (earlier versions) are classified by
/// [`parse_config`] alone.
fn validate_as_train(text: &str) -> Result<()> {
    match crate::config::Config::from_toml(text, "config.toml") {
        Ok(_) | Err(crate::config::ConfigError::Parse { .. }) => Ok(()),
        Err(e) => Err(anyhow::Error::new(e)
            .context("config.toml is not a configuration `macacc train` accepts")),
    }
}

/// Read one run directory; `Err` says why it cannot be used.
pub(super) fn load_run(dir: &Path, notes: &mut Vec<String>, name: &str) -> Result<Run> {
    // An archived run is used only as it was archived.
    let archived = super::files::verify(dir)?;
    let text = read_text(dir, "config.toml", CONFIG_LIMIT).context("cannot read config.toml")?;
    let config = parse_config(&text)?;
    validate_as_train(&text)?;
    let mut curve = Vec::new();
    let train = dir.join("train.csv");
    let bytes = if train.exists() {
        match crate::io::read_bounded(&train, CURVE_LIMIT) {
            Ok(b) => Some(b),
            Err(e) => {
                notes.push(format!("{name}: train.csv unreadable ({e}); no curve"));
                None
            }
        }
    } else {
        None
    };
    if let Some(bytes) = bytes {
        let mut rd = csv::Reader::from_reader(bytes.as_slice());
        let mut non_finite = Vec::new();
        for (i, row) in rd.deserialize::<CurvePoint>().enumerate() {
            match row {
                Ok(p) if p.reward.is_finite() => curve.push(p),
                Ok(p) => non_finite.push((i + 2, p.step)),
                Err(e) => {
                    notes.push(format!(
                        "{name}: train.csv row {} unreadable ({e}); curve cut there",
                        i + 2
                    ));
                    break;
                }
            }
        }
        if let Some(&(row, step)) = non_finite.first() {
            notes.push(format!(
                "{name}: train.csv has {} row(s) with a non-finite reward (first: row {row}, step {step}); left out of the curve",
                non_finite.len()
            ));
        }
    }
    let mut evals = BTreeMap::new();
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot list {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    files.sort();
    for f in files {
        let Some(fname) = f.file_name().and_then(|n| n.to_str()) else {
            continue;
        };
        let eval_name = if fname == "eval.json" {
            "test".to_string()
        } else if let Some(n) = fname
            .strip_prefix("eval-")
            .and_then(|n| n.strip_suffix(".json"))
        {
            n.to_string()
        } else {
            continue;
        };
        // A sweep's eval-test.json wins over a hand-made eval.json.
        if fname == "eval.json" && evals.contains_key("test") {
            continue;
        }
        let parsed = read_text(dir, fname, JSON_LIMIT)
            .and_then(|t| serde_json::from_str::<Eval>(&t).map_err(anyhow::Error::from))
            .and_then(|e| {
                // A NaN mean would sort and print as a number.
                if e.summary.reward.is_finite() {
                    Ok(e)
                } else {
                    bail!(
                        "its summary reward is {}, not a finite number",
                        e.summary.reward
                    )
                }
            });
        match parsed {
            Ok(e) => {
                evals.insert(eval_name, e);
            }
            Err(e) => notes.push(format!("{name}: {fname} unreadable ({e}); ignored")),
        }
    }
    let comm = if dir.join("comm.json").exists() {
        match read_text(dir, "comm.json", JSON_LIMIT).and_then(|t| parse_comm(&t)) {
            Ok(c) => Some(c),
            Err(e) => {
                notes.push(format!("{name}: comm.json unreadable ({e:#}); ignored"));
                None
            }
        }
    } else {
        None
    };
    // A sweep's state, when there is one; unreadable is worth a note.
    let state = if dir.join("sweep-state.json").exists() {
        match read_text(dir, "sweep-state.json", CONFIG_LIMIT).and_then(|t| {
            serde_json::from_str::<serde_json::Value>(&t).map_err(anyhow::Error::from)
        }) {
            Ok(v) => Some(v),
            Err(e) => {
                notes.push(format!(
                    "{name}: sweep-state.json unreadable ({e:#}); its training time ignored"
                ));
                None
            }
        }
    } else {
        None
    };
    // The training's own file, read and checked by its owner.
    let timing = match crate::train::rundir::Timing::load(dir) {
        Ok(t) => t.map(|t| (t.train_seconds, t.from_step)),
        Err(e) => {
            notes.push(format!("{name}: {e:#}; ignored"));
            None
        }
    };
    let swept = || {
        state
            .as_ref()
            .and_then(|v| v.get("seconds")?.get("train")?.as_f64())
    };
    let (train_seconds, train_from_step) = match timing {
        Some((s, 0)) => (Some(s), 0),
        // Both are lower bounds then: the larger is the better one.
        Some((s, from)) => (Some(swept().map_or(s, |w| w.max(s))), from),
        None => (swept(), 0),
    };
    Ok(Run {
        dir: dir.to_path_buf(),
        config,
        curve,
        evals,
        comm,
        train_seconds,
        train_from_step,
        archived,
    })
}

/// Load every run under `root`. Runs that cannot be classified are skipped
/// with a note; `root` itself must be a readable directory.
pub fn load_runs(root: &Path) -> Result<Loaded> {
    load_all(&[root])
}

/// The content key of a run: its configuration, curve and evaluations
/// (FNV-1a of their bytes). Two directories with the same key are copies
/// of one run; None when the run has no curve and no evaluation yet.
fn content_key(dir: &Path) -> Option<u64> {
    let mut names = vec!["config.toml".to_string(), "train.csv".to_string()];
    let mut evals: Vec<String> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("eval") && n.ends_with(".json"))
        .collect();
    evals.sort();
    if evals.is_empty() && !dir.join("train.csv").is_file() {
        return None;
    }
    names.extend(evals);
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for n in names {
        let bytes = crate::io::read_bounded(&dir.join(&n), CURVE_LIMIT).unwrap_or_default();
        for b in n.bytes().chain([0]).chain(bytes).chain([0]) {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    Some(h)
}

/// FNV-1a of a run's config.toml: the same file is the same run.
fn config_key(dir: &Path) -> Option<u64> {
    let bytes = crate::io::read_bounded(&dir.join("config.toml"), CONFIG_LIMIT).ok()?;
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    Some(h)
}

/// Load every run under each of `roots`, each run once: a directory
/// reached twice (the same root given twice, a root inside another, a
/// symbolic link) and a copy of a run (the same configuration, curve and
/// evaluations) are counted once, with a note naming both.
pub fn load_all(roots: &[&Path]) -> Result<Loaded> {
    let mut found: Vec<(PathBuf, String)> = Vec::new();
    for root in roots {
        if !root.is_dir() {
            bail!(
                "{} is not a directory (give the directory holding the run directories)",
                root.display()
            );
        }
        let mut dirs = Vec::new();
        find_run_dirs(root, &mut dirs)?;
        let label = |d: &Path| {
            if roots.len() > 1 {
                d.display().to_string()
            } else {
                rel(root, d)
            }
        };
        found.extend(dirs.into_iter().map(|d| {
            let n = label(&d);
            (d, n)
        }));
    }
    let mut out = Loaded::default();
    let mut by_path: BTreeMap<PathBuf, String> = BTreeMap::new();
    let mut by_content: BTreeMap<u64, String> = BTreeMap::new();
    let mut by_config: BTreeMap<u64, usize> = BTreeMap::new();
    let bar = progress_bar(found.len());
    for (d, name) in found {
        if let Some(b) = &bar {
            b.inc(1);
        }
        let canon = std::fs::canonicalize(&d).unwrap_or_else(|_| d.clone());
        if let Some(first) = by_path.get(&canon) {
            out.notes.push(format!(
                "{name}: the same directory as {first} ({}); counted once",
                canon.display()
            ));
            continue;
        }
        by_path.insert(canon, name.clone());
        if let Some(key) = content_key(&d) {
            if let Some(first) = by_content.get(&key) {
                out.notes.push(format!(
                    "{name}: a copy of {first} (the same config.toml, train.csv and evaluations); counted once"
                ));
                continue;
            }
            by_content.insert(key, name.clone());
        }
        match load_run(&d, &mut out.notes, &name) {
            Ok(r) => {
                // An archived copy of a run that is also here live (the same
                // config.toml, so the same run) gives way to the live one,
                // which may have gone on since (more evaluations).
                let key = config_key(&d);
                match key.and_then(|k| by_config.get(&k).copied()) {
                    Some(i) if out.runs[i].archived != r.archived => {
                        let (live, old) = if r.archived {
                            (out.runs[i].dir.display().to_string(), name.clone())
                        } else {
                            (name.clone(), out.runs[i].dir.display().to_string())
                        };
                        out.notes.push(format!(
                            "{old}: an archived copy of {live} (the same config.toml); the live run is counted"
                        ));
                        if !r.archived {
                            out.runs[i] = r;
                        }
                    }
                    _ => {
                        if let Some(k) = key {
                            by_config.entry(k).or_insert(out.runs.len());
                        }
                        out.runs.push(r);
                    }
                }
            }
            Err(e) => out.notes.push(format!("{name}: skipped ({e:#})")),
        }
    }
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    Ok(out)
}

/// A progress bar over the runs read, on a terminal and for many runs.
fn progress_bar(n: usize) -> Option<indicatif::ProgressBar> {
    use std::io::IsTerminal;
    (n >= 50 && std::io::stderr().is_terminal()).then(|| {
        let b = indicatif::ProgressBar::new(n as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template("reading runs {bar:40} {pos}/{len}  eta {eta}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_current_layout_with_defaults() {
        let c = parse_config(
            "[env]\nscenario = \"slowdown\"\nvehicles = 8\n[train]\nalgorithm = \"macacc\"\nseed = 3\n[consensus]\nquantize = 2\n",
        )
        .unwrap();
        assert_eq!(c.environment, "cacc");
        assert_eq!(c.scenario, "slowdown");
        assert_eq!(c.vehicles, Some(8));
        assert_eq!(c.seed, 3);
        assert_eq!(c.label(), "QMACACC(2)");
        assert_eq!(c.full_label(), "QMACACC(2)");
        assert_eq!(c.eps_c, Some(1e-4));
    }

    #[test]
    fn reads_the_per_environment_layout() {
        let c = parse_config(
            "environment = \"cacc\"\n[cacc]\nscenario = \"catchup\"\nvehicles = 2\n[train]\nalgorithm = \"fprint\"\nseed = 1\n[consensus]\neps_c = 0.5\n",
        )
        .unwrap();
        assert_eq!((c.scenario.as_str(), c.vehicles), ("catchup", Some(2)));
        // eps_c is MACACC's; FPrint runs group without it.
        assert_eq!(c.eps_c, None);
        let a = parse_config("environment = \"atsc\"\n[train]\nalgorithm = \"ia2c\"\nseed = 1\n")
            .unwrap();
        assert_eq!((a.scenario.as_str(), a.vehicles), ("atsc", None));
    }

    #[test]
    fn study_variants_are_told_apart() {
        let base = "[env]\nscenario = \"catchup\"\nvehicles = 8\n[train]\nalgorithm = \"macacc\"\nseed = 1\n";
        let all = format!(
            "{base}[reference]\nglobal_clip = true\nsequential_consensus = true\nrollout_value = true\nquantizer = true\n"
        );
        assert_eq!(parse_config(&all).unwrap().full_label(), "MACACC [ref]");
        let one = format!("{base}[reference]\nglobal_clip = true\nquantizer = false\n");
        assert_eq!(parse_config(&one).unwrap().full_label(), "MACACC [clip]");
        let lr = base.replace(
            "seed = 1\n",
            "seed = 1\ncritic_lr = 0.00025\nlr_decay = \"linear\"\n",
        );
        assert_eq!(
            parse_config(&lr).unwrap().full_label(),
            "MACACC [critic lr 2.5e-4, lr linear]"
        );
        // Defaults written out are no variant.
        let plain = base.replace("seed = 1\n", "seed = 1\nlr_decay = \"constant\"\n");
        assert_eq!(parse_config(&plain).unwrap().full_label(), "MACACC");
        let bad = format!("{base}[reference]\nglobal_clip = 1\n");
        assert!(format!("{:#}", parse_config(&bad).unwrap_err()).contains("reference.global_clip"));
    }

    #[test]
    fn unclassifiable_configs_say_what_is_missing() {
        let e = parse_config("[train]\nalgorithm = \"ia2c\"\nseed = 1\n").unwrap_err();
        assert!(format!("{e:#}").contains("scenario"), "{e:#}");
        let e = parse_config("[env]\nscenario = \"catchup\"\n[train]\nseed = 1\n").unwrap_err();
        assert!(format!("{e:#}").contains("algorithm"), "{e:#}");
        let e = parse_config("[env]\nscenario = 3\n").unwrap_err();
        assert!(format!("{e:#}").contains("env.scenario"), "{e:#}");
    }

    #[test]
    fn comm_costs_per_agent_and_link() {
        // 2 agents, 10 env steps; 400 parameter bytes on 2 links, step
        // messages 100 + 60 bytes forward and 40 gradient on the same links.
        let text = r#"{"bits_per_parameter": 4.0, "total_bits": 3200, "total_bytes": 400,
          "parameters_sent": 800, "full_precision_bits": 25600, "fraction_of_full_precision": 0.125,
          "messages": 4,
          "per_agent": [{"agent":0},{"agent":1}],
          "per_link": [{"from":0,"to":1,"messages":2,"bytes":200,"parameters":400},
                       {"from":1,"to":0,"messages":2,"bytes":200,"parameters":400}],
          "step_messages": {"message":"x","floats_per_message":1,"env_steps":10,
            "forward_messages":5,"forward_bytes":160,"gradient_messages":2,"gradient_bytes":40,
            "bytes_per_agent_per_step":10.0,
            "per_link":[{"from":0,"to":1,"forward_bytes":100,"gradient_bytes":40},
                        {"from":1,"to":0,"forward_bytes":60,"gradient_bytes":0}]},
          "total_bytes_per_agent_per_step": 30.0}"#;
        let c = parse_comm(text).unwrap();
        assert_eq!(c.param_bytes_per_agent_step, 400.0 / 20.0);
        assert_eq!(c.step_bytes_per_agent_step, 200.0 / 20.0);
        assert_eq!(c.total_bytes_per_agent_step, 30.0);
        // (200 + 140 + 200 + 60) bytes over 2 links and 10 steps.
        assert_eq!(c.bytes_per_link_step, 30.0);
        assert_eq!(c.bits_per_parameter, 4.0);
        assert!(c.sends_parameters);
    }
}

/// Hand-made runs for the report's unit tests.
#[cfg(test)]
pub(crate) mod fixtures {
    use super::{CurvePoint, Eval, EvalSummary, Run, parse_config};
    use std::collections::BTreeMap;

    /// An evaluation summary of 50 episodes.
    fn summary(reward: f64, collisions: usize) -> EvalSummary {
        EvalSummary {
            reward,
            episodes: 50,
            avg_headway: None,
            avg_velocity: None,
            collisions,
            avg_queue: None,
            avg_wait_s: None,
            avg_trip_delay_s: None,
            arrived: None,
            sampled: None,
            measures: None,
        }
    }

    /// A finished 1M-step run of `config` (TOML) in `dir`: a one-point
    /// curve at `reward`, a `test` evaluation of `reward` with `collisions`
    /// of 50 episodes and, if given, a `validation` one of 50 episodes
    /// without collisions.
    pub(crate) fn run(
        dir: &str,
        config: &str,
        reward: f64,
        collisions: usize,
        validation: Option<f64>,
    ) -> Run {
        let mut evals = BTreeMap::new();
        let eval = |summary| Eval {
            summary,
            episodes: vec![],
            channel: None,
        };
        evals.insert("test".to_string(), eval(summary(reward, collisions)));
        if let Some(v) = validation {
            evals.insert("validation".to_string(), eval(summary(v, collisions)));
        }
        Run {
            dir: dir.into(),
            config: parse_config(config).unwrap(),
            curve: vec![CurvePoint {
                step: 1_000_000,
                reward,
                test_collided: None,
            }],
            evals,
            comm: None,
            train_seconds: None,
            train_from_step: 0,
            archived: false,
        }
    }
}
