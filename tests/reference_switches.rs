//! Update traces (`docs/trace.md`) and the reference-compatible switches,
//! checked against expectations computed here from the traced tensors:
//! RMSprop's step from the traced gradient, eq. 8 and ConseNet's mean from
//! the traced blocks, the quantizer's levels from its traced draws, one
//! clip over all agents, the critic's own learning rate.

use std::collections::HashMap;
use std::path::Path;

use macacc::algo::Algorithm;
use macacc::config::{Config, ReferenceSwitches};
use macacc::train::{RunOptions, train_run};

/// A traced update read back: tensors by name (as f64) and the header.
struct Update {
    t: HashMap<String, Vec<f64>>,
    h: serde_json::Value,
}

fn read_update(dir: &Path, k: usize) -> Update {
    let stem = dir.join("trace").join(format!("update-{k:05}"));
    let bytes = std::fs::read(stem.with_extension("safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut t = HashMap::new();
    for (name, v) in st.tensors() {
        let d = v.data();
        let vals: Vec<f64> = match v.dtype() {
            safetensors::Dtype::F32 => d
                .chunks_exact(4)
                .map(|c| f64::from(f32::from_le_bytes([c[0], c[1], c[2], c[3]])))
                .collect(),
            safetensors::Dtype::F64 => d
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                .collect(),
            safetensors::Dtype::I64 => d
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect(),
            other => panic!("unexpected dtype {other:?}"),
        };
        t.insert(name, vals);
    }
    let h = serde_json::from_slice(&std::fs::read(stem.with_extension("json")).unwrap()).unwrap();
    Update { t, h }
}

/// A short traced run (3 vehicles, one episode) in a fresh directory.
fn traced(name: &str, edit: impl FnOnce(&mut Config)) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("macacc-refsw-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut cfg = Config::default();
    cfg.env.vehicles = 3;
    cfg.train.steps = 600;
    cfg.train.seed = 3;
    cfg.train.trace_updates = 3;
    edit(&mut cfg);
    let cfg = cfg.resolved();
    cfg.validate().unwrap();
    let opts = RunOptions {
        dir: dir.clone(),
        resume: false,
        steps: None,
    };
    train_run(Some(cfg), &opts, &mut ()).unwrap();
    dir
}

fn names(u: &Update, i: usize) -> Vec<String> {
    u.h["agents"][i]["params"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect()
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// PyTorch's RMSprop step from the traced state with gradient `g * c` and
/// learning rate `lr` (f64 here: agreement to f32 rounding is expected).
fn rmsprop(before: &[f64], sq: &[f64], g: &[f64], c: f64, lr: f64) -> Vec<f64> {
    before
        .iter()
        .zip(sq)
        .zip(g)
        .map(|((p, s), g)| {
            let g = g * c;
            let s = 0.99 * s + 0.01 * g * g;
            p - lr * g / (s.sqrt() + 1e-5)
        })
        .collect()
}

/// The step each agent took, per tensor, against RMSprop with the given
/// clip factor and learning rate of that tensor.
fn check_steps(u: &Update, clip: impl Fn(usize) -> f64, lr_of: impl Fn(&str) -> f64) {
    let n = u.h["n_agents"].as_u64().unwrap() as usize;
    for i in 0..n {
        for name in names(u, i) {
            let want = rmsprop(
                &u.t[&format!("before.{name}")],
                &u.t[&format!("opt.{name}")],
                &u.t[&format!("grad.{name}")],
                clip(i),
                lr_of(&name),
            );
            let d = max_abs_diff(&want, &u.t[&format!("stepped.{name}")]);
            assert!(d < 2e-6, "agent {i} {name}: step differs by {d}");
        }
    }
}

fn l2(u: &Update, i: usize) -> f64 {
    names(u, i)
        .iter()
        .flat_map(|n| u.t[&format!("grad.{n}")].iter())
        .map(|g| g * g)
        .sum::<f64>()
        .sqrt()
}

#[test]
fn a_traced_run_ends_with_the_untraced_model() {
    let plain = traced("plain", |c| {
        c.train.algorithm = Algorithm::Macacc;
        c.train.trace_updates = 0;
    });
    let with = traced("with", |c| c.train.algorithm = Algorithm::Macacc);
    assert!(!plain.join("trace").exists());
    let a = std::fs::read(plain.join("model.safetensors")).unwrap();
    let b = std::fs::read(with.join("model.safetensors")).unwrap();
    assert!(a == b, "tracing changed the model");
    // Three updates traced, numbered from the run's first.
    for k in 0..3 {
        let u = read_update(&with, k);
        assert_eq!(u.h["update"].as_u64(), Some(k as u64));
        assert_eq!(u.h["batch"].as_u64(), Some(60));
    }
    assert!(!with.join("trace/update-00003.json").exists());
}

#[test]
fn macacc_trace_is_rmsprop_then_eq8() {
    let dir = traced("eq8", |c| c.train.algorithm = Algorithm::Macacc);
    let u = read_update(&dir, 1);
    let max = 40.0;
    check_steps(
        &u,
        |i| {
            let n = l2(&u, i);
            (max / (n + 1e-6)).min(1.0)
        },
        |_| 5e-4,
    );
    // eq. 8: after = stepped + eps_c * sum_j (x_j^k - x_i^k), pre-step values.
    let eps = u.h["settings"]["eps_c"].as_f64().unwrap();
    let nbrs = u.h["neighbors"].clone();
    for i in 0..3 {
        for name in ["lstm_layer_c.weight_ih", "lstm_layer_c.bias_hh"] {
            let own = &u.t[&format!("before.{i}.{name}")];
            let mut want = u.t[&format!("stepped.{i}.{name}")].clone();
            for j in nbrs[i].as_array().unwrap() {
                let j = j.as_u64().unwrap();
                let x = &u.t[&format!("before.{j}.{name}")];
                for ((w, a), b) in want.iter_mut().zip(x).zip(own) {
                    *w += eps * (a - b);
                }
            }
            let d = max_abs_diff(&want, &u.t[&format!("after.{i}.{name}")]);
            assert!(d < 1e-6, "agent {i} {name}: consensus differs by {d}");
        }
    }
}

#[test]
fn global_clip_scales_every_agent_by_one_norm() {
    let dir = traced("global", |c| {
        c.train.algorithm = Algorithm::Ia2c;
        // Small enough that every batch is clipped.
        c.train.max_grad_norm = 1e-3;
        c.reference.global_clip = true;
    });
    let u = read_update(&dir, 0);
    let norm = (0..3).map(|i| l2(&u, i).powi(2)).sum::<f64>().sqrt();
    let c = 1e-3 / (norm + 1e-6);
    assert!(c < 1.0);
    check_steps(&u, |_| c, |_| 5e-4);
    // Per-agent clipping would have given each agent its own factor.
    let own = 1e-3 / (l2(&u, 0) + 1e-6);
    assert!((own - c).abs() > 1e-3 * c);
}

#[test]
fn sequential_consensenet_reads_its_predecessors_new_blocks() {
    let dir = traced("seq", |c| {
        c.train.algorithm = Algorithm::Consensus;
        c.reference.sequential_consensus = true;
    });
    let u = read_update(&dir, 0);
    let tensor = "lstm_layers.{}.weight_hh";
    let get = |what: &str, i: usize| {
        u.t[&format!("{what}.{}", tensor.replace("{}", &i.to_string()))].clone()
    };
    // Gauss-Seidel along the chain 0 - 1 - 2, from the post-step blocks.
    let x: Vec<Vec<f64>> = (0..3).map(|i| get("stepped", i)).collect();
    let mean = |vs: &[&Vec<f64>]| -> Vec<f64> {
        (0..vs[0].len())
            .map(|k| vs.iter().map(|v| v[k]).sum::<f64>() / vs.len() as f64)
            .collect()
    };
    let y0 = mean(&[&x[0], &x[1]]);
    let y1 = mean(&[&x[1], &y0, &x[2]]);
    let y2 = mean(&[&x[2], &y1]);
    for (i, y) in [y0, y1, y2].iter().enumerate() {
        let d = max_abs_diff(y, &get("after", i));
        assert!(
            d < 1e-6,
            "agent {i}: differs from the sequential mean by {d}"
        );
    }
    // The simultaneous mean differs for agent 1.
    let simul = mean(&[&x[1], &x[0], &x[2]]);
    assert!(max_abs_diff(&simul, &get("after", 1)) > 1e-6);
}

#[test]
fn critic_lr_applies_to_the_critic_only() {
    let dir = traced("clr", |c| {
        c.train.algorithm = Algorithm::Macacc;
        c.train.critic_lr = Some(2.5e-4);
        c.consensus.eps_c = Some(0.0);
    });
    let u = read_update(&dir, 0);
    check_steps(
        &u,
        |i| (40.0 / (l2(&u, i) + 1e-6)).min(1.0),
        |name| {
            if name.contains("_c.") || name.contains("critic_head") {
                2.5e-4
            } else {
                5e-4
            }
        },
    );
}

/// `E[Q(x)] = sign(x) (r - |x|)` for the reference rule with n = 1 (it
/// sends `r` with probability `1 - |x|/r`), against the paper rule's `x`.
#[test]
fn reference_quantizer_is_the_complement_rule() {
    let dir = traced("quant", |c| {
        c.train.algorithm = Algorithm::Macacc;
        c.consensus.quantize = 1;
        c.reference.quantizer = true;
    });
    let u = read_update(&dir, 0);
    let ranges = [0.5, 0.42, 0.3, 0.3];
    for i in 0..3 {
        for (k, t) in ["weight_ih", "weight_hh", "bias_ih", "bias_hh"]
            .iter()
            .enumerate()
        {
            let name = format!("{i}.lstm_layer_c.{t}");
            let x = &u.t[&format!("before.{name}")];
            let draws = &u.t[&format!("draws.{name}")];
            let sent = &u.t[&format!("sent.{name}")];
            let r = ranges[k];
            for ((&x, &d), &q) in x.iter().zip(draws).zip(sent) {
                let b = if x == 0.0 || x.abs() >= r {
                    0.0
                } else if d > x.abs() / r {
                    1.0
                } else {
                    0.0
                };
                let want = r * x.signum() * b;
                assert!(
                    (want - q).abs() < 1e-6,
                    "{name}: x {x} draw {d} sent {q}, want {want}"
                );
            }
        }
    }
    // The bias, over many coordinates: the mean of Q(x) - sign(x)(r - |x|) is ~0.
    let x = &u.t["before.1.lstm_layer_c.weight_hh"];
    let q = &u.t["sent.1.lstm_layer_c.weight_hh"];
    let r = 0.42;
    let inside: Vec<(f64, f64)> = x
        .iter()
        .zip(q)
        .filter(|(x, _)| x.abs() < r && **x != 0.0)
        .map(|(a, b)| (*a, *b))
        .collect();
    let n = inside.len() as f64;
    let bias = inside
        .iter()
        .map(|(x, q)| q - x.signum() * (r - x.abs()))
        .sum::<f64>()
        / n;
    // Each term has variance below r^2; 5 standard errors.
    assert!(
        bias.abs() < 5.0 * r / n.sqrt(),
        "mean deviation {bias} over {n} coordinates"
    );
}

#[test]
fn reference_rollout_acts_alike_until_the_first_batch_boundary() {
    let run = |on: bool, name: &str| {
        traced(name, |c| {
            c.train.algorithm = Algorithm::Ia2c;
            c.reference = ReferenceSwitches {
                rollout_value: on,
                ..ReferenceSwitches::default()
            };
        })
    };
    let (a, b) = (run(false, "roll-off"), run(true, "roll-on"));
    let (a0, b0) = (read_update(&a, 0), read_update(&b, 0));
    // The first batch acts from the same states with the same draws...
    assert_eq!(a0.t["batch.0.actions"], b0.t["batch.0.actions"]);
    assert_eq!(a0.t["batch.1.obs"], b0.t["batch.1.obs"]);
    // ...but stores the values of a second recurrent step.
    assert!(max_abs_diff(&a0.t["batch.0.values"], &b0.t["batch.0.values"]) > 1e-6);
}

#[test]
fn the_trace_flag_traces_a_new_run_and_is_refused_on_resume() {
    let dir = std::env::temp_dir().join(format!("macacc-refsw-{}-cli", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let d = dir.to_str().unwrap();
    let run = |args: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_macacc"))
            .args(args)
            .output()
            .unwrap()
    };
    let o = run(&[
        "train",
        "--vehicles",
        "2",
        "--steps",
        "600",
        "--trace-updates",
        "2",
        "--output",
        d,
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(dir.join("trace/update-00001.json").exists());
    assert!(!dir.join("trace/update-00002.json").exists());
    let o = run(&[
        "train",
        "--resume",
        d,
        "--steps",
        "1200",
        "--trace-updates",
        "1",
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--trace-updates"));
}
