//! The sweep file and its expansion into runs.
//!
//! A sweep file is TOML:
//!
//! ```toml
//! [base]                       # configuration keys every run shares
//! "train.steps" = 200000       # dotted keys, or nested tables ([base.env])
//!
//! [grid]                       # every combination of these values
//! "train.algorithm" = ["macacc", "ia2c"]
//! "train.seed" = [1, 2, 3]
//!
//! [[entry]]                    # extra single runs (base + these keys)
//! "train.algorithm" = "macacc"
//! "consensus.quantize" = 1
//!
//! [[evaluation]]               # `macacc evaluate` runs after training
//! name = "unseen"
//! init_range = [2.5, 3.5]
//! when = { "env.scenario" = "catchup" }
//! ```
//!
//! `grid` may also be an array of tables (`[[grid]]`): each is expanded on
//! its own and the runs are united (identical runs counted once). Nothing
//! here knows the configuration's keys: a run's configuration is built by
//! setting dotted keys in a TOML table and validated by
//! [`Config::from_toml`], whose messages name the offending key.

use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashSet};
use thiserror::Error;
use toml::{Table, Value};

use crate::config::{Config, ConfigError};
use crate::env::cacc::validate_init_range;

/// What is wrong with a sweep file or a manifest.
#[derive(Debug, Error)]
pub enum SweepError {
    /// `message` keeps the parser's line breaks (its caret line).
    #[error("invalid sweep file {origin}:\n{message}")]
    Parse { origin: String, message: String },
    #[error("sweep key `{key}`: {message}")]
    Key { key: String, message: String },
    #[error("sweep run {run}: {error}")]
    Config { run: String, error: ConfigError },
    #[error("evaluation `{name}`: {message}")]
    Evaluation { name: String, message: String },
    #[error("invalid manifest {path}: {message}")]
    Manifest { path: String, message: String },
    #[error(
        "the sweep expands to {count} runs, more than the limit of {limit}: check the grid \
         (every combination of its lists is a run), or give --max-entries {count} to plan it anyway"
    )]
    TooMany { count: u128, limit: usize },
}

/// The most runs a sweep may expand to without `--max-entries`: far above
/// any study here (the paper's grid is 96 runs at 3 seeds), far below what
/// exhausts a planner's memory (a manifest entry is about 1 kB).
pub const DEFAULT_MAX_ENTRIES: usize = 10_000;

/// The `macacc evaluate` settings of one evaluation of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalRun {
    /// Name; the result goes to `eval-<name>.json` in the run directory.
    pub name: String,
    /// `--episodes` (seeds 2000, 2010, ...); absent: evaluate's default (50).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episodes: Option<usize>,
    /// `--seeds`, overriding `episodes`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seeds: Option<Vec<u64>>,
    /// `--init-range LO,HI`; absent: the run's own range.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_range: Option<[f64; 2]>,
    /// `--channel-toml`: the V2V channel to evaluate over; absent: the
    /// run's own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub channel: Option<crate::comm::channel::ChannelConfig>,
}

impl EvalRun {
    /// Reject what `macacc evaluate` would reject, naming the evaluation.
    pub fn validate(&self) -> Result<(), SweepError> {
        let err = |message: String| SweepError::Evaluation {
            name: self.name.clone(),
            message,
        };
        if !valid_name(&self.name) {
            return Err(err(
                "the name is used in a file name: allowed letters, digits, '-', '_' and '.' (not first)".into(),
            ));
        }
        use crate::eval::request::MAX_EPISODES;
        if let Some(n) = self.episodes
            && !(1..=MAX_EPISODES).contains(&n)
        {
            return Err(err(format!("episodes = {n}: allowed 1..={MAX_EPISODES}")));
        }
        if self.seeds.as_ref().is_some_and(|s| s.is_empty()) {
            return Err(err("seeds = []: allowed a non-empty list".into()));
        }
        if let Some(s) = &self.seeds
            && s.len() > MAX_EPISODES
        {
            return Err(err(format!(
                "{} seeds: allowed at most {MAX_EPISODES}",
                s.len()
            )));
        }
        if let Some(r) = self.init_range {
            validate_init_range("init_range", r).map_err(|e| err(e.to_string()))?;
        }
        if let Some(c) = &self.channel {
            c.validate().map_err(|e| err(e.to_string()))?;
        }
        Ok(())
    }

    /// The `macacc evaluate` arguments after `--run DIR`.
    pub fn args(&self) -> Vec<String> {
        let mut a = Vec::new();
        if let Some(n) = self.episodes {
            a.extend(["--episodes".to_string(), n.to_string()]);
        }
        if let Some(s) = &self.seeds {
            let list: Vec<String> = s.iter().map(u64::to_string).collect();
            a.extend(["--seeds".to_string(), list.join(",")]);
        }
        if let Some([lo, hi]) = self.init_range {
            a.extend(["--init-range".to_string(), format!("{lo},{hi}")]);
        }
        if let Some(c) = &self.channel {
            // ChannelConfig always serialises (plain keys and tables).
            if let Ok(t) = toml::to_string(c) {
                a.extend(["--channel-toml".to_string(), t]);
            }
        }
        a
    }
}

/// A letters/digits/'-'/'_'/'.' name (not starting with '.'), safe in a file name.
pub(crate) fn valid_name(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 120
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.')
        && !s.starts_with('.')
}

/// An evaluation of the sweep file: settings plus the condition on
/// configuration values that selects the runs it applies to.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct EvaluationSpec {
    name: String,
    #[serde(default)]
    episodes: Option<usize>,
    #[serde(default)]
    seeds: Option<Vec<u64>>,
    #[serde(default)]
    init_range: Option<[f64; 2]>,
    #[serde(default)]
    channel: Option<crate::comm::channel::ChannelConfig>,
    /// Dotted key -> value, or a list of allowed values; all must hold.
    #[serde(default)]
    when: Table,
}

/// Dotted configuration keys with their values.
type Assignments = Vec<(String, Value)>;

/// One planned run.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedRun {
    /// Stable id: readable values plus a hash of the run's settings.
    pub id: String,
    /// The keys the grid or entry set, dotted, with their values.
    pub values: BTreeMap<String, Value>,
    /// The validated configuration.
    pub config: Config,
    /// The evaluations whose condition holds for this run.
    pub evaluations: Vec<EvalRun>,
}

/// Parse a sweep file and expand it into runs (in grid order, then the
/// explicit entries; a run listed twice is kept once), at most
/// [`DEFAULT_MAX_ENTRIES`].
pub fn expand(text: &str, origin: &str) -> Result<Vec<PlannedRun>, SweepError> {
    expand_with(text, origin, DEFAULT_MAX_ENTRIES, &|_, _| {})
}

/// [`expand`] with a limit on the runs (checked before any is built) and
/// `progress(done, total)` called while the runs are validated.
pub fn expand_with(
    text: &str,
    origin: &str,
    max_entries: usize,
    progress: &dyn Fn(usize, usize),
) -> Result<Vec<PlannedRun>, SweepError> {
    let parse_err = |message: String| SweepError::Parse {
        origin: origin.to_string(),
        message,
    };
    let doc: Table =
        toml::from_str(text).map_err(|e| parse_err(e.to_string().trim_end().to_string()))?;
    for k in doc.keys() {
        if !["base", "grid", "entry", "evaluation"].contains(&k.as_str()) {
            return Err(parse_err(format!(
                "unknown top-level key `{k}`: allowed base, grid, entry, evaluation"
            )));
        }
    }
    let base = match doc.get("base") {
        None => Vec::new(),
        Some(Value::Table(t)) => flatten(t)?,
        Some(_) => {
            return Err(parse_err(
                "`base` must be a table of configuration keys".into(),
            ));
        }
    };
    let grids: Vec<&Table> = match doc.get("grid") {
        None => Vec::new(),
        Some(Value::Table(t)) => vec![t],
        Some(Value::Array(a)) => a
            .iter()
            .map(|v| {
                v.as_table()
                    .ok_or_else(|| parse_err("every [[grid]] must be a table".into()))
            })
            .collect::<Result<_, _>>()?,
        Some(_) => {
            return Err(parse_err(
                "`grid` must be a table or [[grid]] tables".into(),
            ));
        }
    };
    let entries: Vec<&Table> = match doc.get("entry") {
        None => Vec::new(),
        Some(Value::Array(a)) => a
            .iter()
            .map(|v| {
                v.as_table()
                    .ok_or_else(|| parse_err("every [[entry]] must be a table".into()))
            })
            .collect::<Result<_, _>>()?,
        Some(_) => return Err(parse_err("`entry` must be [[entry]] tables".into())),
    };
    let evals = parse_evaluations(doc.get("evaluation"), &parse_err)?;

    // The number of runs, before any is built: a grid of a million
    // combinations is refused in microseconds, not after minutes and
    // gigabytes.
    let mut count: u128 = entries.len() as u128;
    for g in &grids {
        let mut n: u128 = 1;
        for (_, v) in flatten(g)? {
            let len = v.as_array().map_or(1, Vec::len) as u128;
            n = n.saturating_mul(len);
        }
        count = count.saturating_add(n);
    }
    if count > max_entries as u128 {
        return Err(SweepError::TooMany {
            count,
            limit: max_entries,
        });
    }

    // Every run: a list of (dotted key, value) assignments over the base.
    let mut assignments: Vec<Vec<(String, Value)>> = Vec::new();
    for g in grids {
        let axes = flatten(g)?;
        let mut lists = Vec::with_capacity(axes.len());
        for (key, v) in axes {
            let Value::Array(values) = v else {
                return Err(SweepError::Key {
                    key,
                    message: format!("a grid value must be a list of values, got {v}"),
                });
            };
            if values.is_empty() {
                return Err(SweepError::Key {
                    key,
                    message: "the grid list is empty: allowed one or more values".into(),
                });
            }
            lists.push((key, values));
        }
        // The cartesian product, last key varying fastest.
        let mut combos: Vec<Vec<(String, Value)>> = vec![Vec::new()];
        for (key, values) in &lists {
            combos = combos
                .into_iter()
                .flat_map(|c| {
                    values.iter().map(move |v| {
                        let mut c = c.clone();
                        c.push((key.clone(), v.clone()));
                        c
                    })
                })
                .collect();
        }
        assignments.extend(combos);
    }
    for e in entries {
        assignments.push(flatten(e)?);
    }
    if assignments.is_empty() {
        // A sweep of the base alone is one run.
        assignments.push(Vec::new());
    }

    let mut runs = Vec::with_capacity(assignments.len());
    let mut seen = HashSet::new();
    let total = assignments.len();
    for (k, a) in assignments.into_iter().enumerate() {
        progress(k, total);
        let run = build_run(&base, a, &evals)?;
        if seen.insert(run.id.clone()) {
            runs.push(run);
        }
    }
    Ok(runs)
}

fn parse_evaluations(
    v: Option<&Value>,
    parse_err: &dyn Fn(String) -> SweepError,
) -> Result<Vec<(EvalRun, Assignments)>, SweepError> {
    let list = match v {
        None => return Ok(Vec::new()),
        Some(Value::Array(a)) => a,
        Some(_) => {
            return Err(parse_err(
                "`evaluation` must be [[evaluation]] tables".into(),
            ));
        }
    };
    let mut out = Vec::with_capacity(list.len());
    for (k, v) in list.iter().enumerate() {
        let spec: EvaluationSpec = v.clone().try_into().map_err(|e: toml::de::Error| {
            parse_err(format!(
                "evaluation #{}: {}",
                k + 1,
                e.to_string().trim_end().replace('\n', " ")
            ))
        })?;
        let run = EvalRun {
            name: spec.name,
            episodes: spec.episodes,
            seeds: spec.seeds,
            init_range: spec.init_range,
            channel: spec.channel.clone(),
        };
        run.validate()?;
        let when = flatten(&spec.when)?;
        for (key, value) in &when {
            // The condition's key must be a configuration key: a default
            // configuration with that key set to (one of) the value(s) must
            // parse. Out-of-range values are fine here.
            let probe = match value {
                Value::Array(a) if !a.is_empty() => a[0].clone(),
                v => v.clone(),
            };
            let mut t = Table::new();
            set_dotted(&mut t, key, probe)?;
            let text = toml::to_string(&t).unwrap_or_default();
            if let Err(e @ ConfigError::Parse { .. }) = Config::from_toml(&text, "the condition") {
                return Err(SweepError::Evaluation {
                    name: run.name,
                    message: format!("condition on `{key}`: {e}"),
                });
            }
        }
        out.push((run, when));
    }
    Ok(out)
}

/// Flatten nested tables into dotted keys (a quoted "a.b" key and a
/// nested a.b are the same key; giving both is an error).
fn flatten(t: &Table) -> Result<Vec<(String, Value)>, SweepError> {
    fn walk(prefix: &str, t: &Table, out: &mut Vec<(String, Value)>) {
        for (k, v) in t {
            let key = if prefix.is_empty() {
                k.clone()
            } else {
                format!("{prefix}.{k}")
            };
            match v {
                Value::Table(sub) => walk(&key, sub, out),
                _ => out.push((key, v.clone())),
            }
        }
    }
    let mut out = Vec::new();
    walk("", t, &mut out);
    let mut seen = HashSet::new();
    for (k, _) in &out {
        if !seen.insert(k.as_str()) {
            return Err(SweepError::Key {
                key: k.clone(),
                message: "given twice (as a dotted key and in a table)".into(),
            });
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

/// Set `a.b.c = v` in a table, creating the intermediate tables.
pub(crate) fn set_dotted(t: &mut Table, key: &str, v: Value) -> Result<(), SweepError> {
    let err = |message: &str| SweepError::Key {
        key: key.to_string(),
        message: message.to_string(),
    };
    let parts: Vec<&str> = key.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err(err("a dotted key has an empty part"));
    }
    let (last, path) = parts.split_last().ok_or_else(|| err("empty key"))?;
    let mut cur = t;
    for p in path {
        let entry = cur
            .entry(p.to_string())
            .or_insert_with(|| Value::Table(Table::new()));
        cur = entry
            .as_table_mut()
            .ok_or_else(|| err("a part of this key is already set to a value, not a table"))?;
    }
    if cur.get(*last).is_some_and(Value::is_table) {
        return Err(err("this key is a table of keys, not a value"));
    }
    cur.insert(last.to_string(), v);
    Ok(())
}

/// The value at a dotted key, if any.
fn get_dotted<'a>(t: &'a Table, key: &str) -> Option<&'a Value> {
    let mut parts = key.split('.');
    let mut v = t.get(parts.next()?)?;
    for p in parts {
        v = v.as_table()?.get(p)?;
    }
    Some(v)
}

/// Equality that treats an integer and a float of the same value alike.
fn same(a: &Value, b: &Value) -> bool {
    match (a, b) {
        (Value::Integer(x), Value::Float(y)) | (Value::Float(y), Value::Integer(x)) => {
            *x as f64 == *y
        }
        (Value::Array(x), Value::Array(y)) => {
            x.len() == y.len() && x.iter().zip(y).all(|(a, b)| same(a, b))
        }
        _ => a == b,
    }
}

fn build_run(
    base: &[(String, Value)],
    values: Vec<(String, Value)>,
    evals: &[(EvalRun, Assignments)],
) -> Result<PlannedRun, SweepError> {
    let mut table = Table::new();
    for (k, v) in base.iter().chain(values.iter()) {
        set_dotted(&mut table, k, v.clone())?;
    }
    let describe = || {
        if values.is_empty() {
            "(the base)".to_string()
        } else {
            values
                .iter()
                .map(|(k, v)| format!("{k}={v}"))
                .collect::<Vec<_>>()
                .join(" ")
        }
    };
    let text = toml::to_string(&table).map_err(|e| SweepError::Key {
        key: describe(),
        message: e.to_string(),
    })?;
    let config = Config::from_toml(&text, "(the sweep's configuration)").map_err(|error| {
        SweepError::Config {
            run: describe(),
            error,
        }
    })?;
    // Conditions read the run's settings, then the configuration's values
    // (defaults included).
    let full: Table = toml::from_str(&config.to_toml()).unwrap_or_default();
    let evaluations = evals
        .iter()
        .filter(|(_, when)| {
            when.iter().all(|(key, want)| {
                let have = get_dotted(&table, key).or_else(|| get_dotted(&full, key));
                have.is_some_and(|h| match want {
                    Value::Array(opts) => same(h, want) || opts.iter().any(|o| same(h, o)),
                    w => same(h, w),
                })
            })
        })
        .map(|(e, _)| e.clone())
        .collect::<Vec<_>>();
    if config.environment == crate::config::Environment::Atsc
        && let Some((e, s)) = evaluations.iter().find_map(|e| {
            let big = e
                .seeds
                .as_ref()?
                .iter()
                .find(|&&s| s > crate::request::MAX_SUMO_SEED)?;
            Some((e, *big))
        })
    {
        return Err(SweepError::Evaluation {
            name: e.name.clone(),
            message: format!(
                "seed {s} applies to traffic-signal run {}: SUMO takes seeds 0..={}",
                describe(),
                crate::request::MAX_SUMO_SEED
            ),
        });
    }
    if config.environment == crate::config::Environment::Atsc
        && let Some(e) = evaluations.iter().find(|e| e.init_range.is_some())
    {
        // Found here, not after hours of training: `evaluate` refuses it.
        return Err(SweepError::Evaluation {
            name: e.name.clone(),
            message: format!(
                "init_range applies to run {} on the traffic-signal grid (environment = \"atsc\"), which has no initial-condition range: \
                 allowed only for platoon runs (restrict the evaluation with `when = {{ environment = \"cacc\" }}`)",
                describe()
            ),
        });
    }
    // Evaluations may share a name when their conditions never both hold
    // (e.g. `unseen` with a range per scenario); a run gets one per name.
    let mut names = HashSet::new();
    for e in &evaluations {
        if !names.insert(e.name.as_str()) {
            return Err(SweepError::Evaluation {
                name: e.name.clone(),
                message: format!(
                    "two evaluations of this name apply to run {}: make their `when` conditions exclusive",
                    describe()
                ),
            });
        }
    }
    Ok(PlannedRun {
        id: run_id(&values, &table),
        values: values.into_iter().collect(),
        config,
        evaluations,
    })
}

/// The run id: the values the grid/entry set (text values first, then
/// `<key><value>` for numbers), then 8 hex digits of the FNV-1a hash of the
/// run's whole sweep table in canonical form. It depends only on the run's
/// own settings, never on its position in the sweep.
pub fn run_id(values: &[(String, Value)], table: &Table) -> String {
    let mut words: Vec<String> = Vec::new();
    let mut rest: Vec<String> = Vec::new();
    for (k, v) in values {
        let last = k.rsplit('.').next().unwrap_or(k);
        match v {
            Value::String(s) => words.push(s.clone()),
            Value::Array(a) => rest.push(format!(
                "{last}{}",
                a.iter().map(scalar).collect::<Vec<_>>().join("-")
            )),
            v => rest.push(format!("{last}{}", scalar(v))),
        }
    }
    words.extend(rest);
    let mut slug: String = words
        .join("_")
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '.' || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect();
    slug.truncate(80);
    if slug.is_empty() {
        slug = "base".to_string();
    }
    let mut canon = String::new();
    canonical(table, &mut canon);
    format!("{slug}-{:08x}", fnv1a(canon.as_bytes()) >> 32)
}

fn scalar(v: &Value) -> String {
    match v {
        Value::String(s) => s.clone(),
        v => v.to_string(),
    }
}

/// Keys sorted, every level: the same settings give the same text
/// whatever order or nesting style the sweep file used.
fn canonical(t: &Table, out: &mut String) {
    let mut keys: Vec<&String> = t.keys().collect();
    keys.sort();
    for k in keys {
        out.push_str(&format!("{k:?}="));
        match &t[k] {
            Value::Table(sub) => {
                out.push('{');
                canonical(sub, out);
                out.push('}');
            }
            v => out.push_str(&v.to_string()),
        }
        out.push(';');
    }
}

/// 64-bit FNV-1a: a fixed, documented hash (std's hasher may change
/// between Rust releases, and ids must not).
pub(crate) fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv1a_matches_the_published_test_vectors() {
        // From the FNV reference (draft-eastlake-fnv): "" and "a".
        assert_eq!(fnv1a(b""), 0xcbf29ce484222325);
        assert_eq!(fnv1a(b"a"), 0xaf63dc4c8601ec8c);
        assert_eq!(fnv1a(b"foobar"), 0x85944171f73967e8);
    }

    #[test]
    fn dotted_and_nested_keys_are_the_same_run() {
        let a = expand("[base]\n\"env.vehicles\" = 3\n", "a").unwrap();
        let b = expand("[base.env]\nvehicles = 3\n", "b").unwrap();
        assert_eq!(a.len(), 1);
        assert_eq!(a[0].id, b[0].id);
        assert_eq!(a[0].config.env.vehicles, 3);
        let both = expand(
            "[base]\n\"env.vehicles\" = 3\n[base.env]\nvehicles = 4\n",
            "c",
        );
        assert!(both.unwrap_err().to_string().contains("env.vehicles"));
    }

    #[test]
    fn set_dotted_rejects_a_value_used_as_a_table() {
        let mut t = Table::new();
        set_dotted(&mut t, "env.vehicles", Value::Integer(3)).unwrap();
        let e = set_dotted(&mut t, "env.vehicles.x", Value::Integer(1)).unwrap_err();
        assert!(e.to_string().contains("env.vehicles.x"), "{e}");
        assert!(set_dotted(&mut t, "env..x", Value::Integer(1)).is_err());
    }

    #[test]
    fn integers_and_floats_compare_by_value_in_conditions() {
        assert!(same(&Value::Integer(2), &Value::Float(2.0)));
        assert!(!same(&Value::Integer(2), &Value::Float(2.5)));
    }
}
