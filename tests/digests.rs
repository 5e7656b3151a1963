//! Bit guards: a short fixed training run of every algorithm (and
//! QMACACC(1)) on both scenarios must reproduce a committed digest of its
//! model tensors and its training curve. A change meant to keep the
//! numerics keeps these; a change meant to alter them updates the table in
//! the same commit and says why (then re-runs the affected RESULTS.md rows).

use macacc::algo::Algorithm;
use macacc::config::Config;
use macacc::env::cacc::{CaccEnv, Scenario};
use macacc::train::{Trainer, curve_csv};

/// FNV-1a, 64 bit: a stable digest with no dependency.
fn fnv1a(state: &mut u64, bytes: &[u8]) {
    for &b in bytes {
        *state ^= u64::from(b);
        *state = state.wrapping_mul(0x0000_0100_0000_01b3);
    }
}

/// The digest of a 3-vehicle run of `steps` training steps.
fn digest(algorithm: Algorithm, scenario: Scenario, quantize: u32) -> String {
    let mut cfg = Config::default();
    cfg.env.vehicles = 3;
    cfg.env.scenario = scenario;
    cfg.train.algorithm = algorithm;
    cfg.train.steps = 2400;
    cfg.train.seed = 5;
    cfg.consensus.quantize = quantize;
    let cfg = cfg.resolved();
    let mut t = Trainer::new(cfg.clone(), CaccEnv::new(&cfg.env)).unwrap();
    while !t.finished() {
        t.advance().unwrap();
    }
    t.flush().unwrap();
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for p in t.params() {
        for v in p {
            fnv1a(&mut h, &v.to_le_bytes());
        }
    }
    let mut c = 0xcbf2_9ce4_8422_2325u64;
    fnv1a(&mut c, curve_csv(t.rows()).as_bytes());
    format!("{h:016x}-{c:016x}")
}

/// (algorithm, quantize, catchup digest, slowdown digest).
const EXPECTED: [(&str, u32, &str, &str); 8] = [
    (
        "macacc",
        0,
        "80072c81979fdb1a-470806fed00c127c",
        "6663861d22f8311c-931492e149702256",
    ),
    (
        "macacc",
        1,
        "ea874f01248075a5-809b0db14276aeee",
        "de54529ac2ef7144-7639fff89cfc15bd",
    ),
    (
        "ia2c",
        0,
        "e6688a0e4b6e57be-f546aedfea1f2e7b",
        "d08ee0f95c8367f0-04de1a902b7dadb4",
    ),
    (
        "fprint",
        0,
        "d2cca38a85691457-3067a65405e3f81c",
        "5575c4a5451ec75c-245fc9210719a0f6",
    ),
    (
        "consensus",
        0,
        "7f5402e427520050-694799b3e5298dbe",
        "148c0e935a11f6ff-cb6e93623c8eb1d9",
    ),
    (
        "neurcomm",
        0,
        "6777095face2d7b5-9de362dae17faff2",
        "6b96006f111b923a-74d69e0cb18cf738",
    ),
    (
        "commnet",
        0,
        "09a61c5a5e5c36cd-1ccd68fee03f446a",
        "1686993d14e9a921-c521f63e90ee6c0d",
    ),
    (
        "dial",
        0,
        "a409ca35d270f335-02daf4f9dba3e83a",
        "785723dfa3866b39-538ede196a24e744",
    ),
];

#[test]
fn every_algorithm_reproduces_its_committed_digest() {
    let mut failures = Vec::new();
    let mut table = String::new();
    for (name, q, want_c, want_s) in EXPECTED {
        let alg: Algorithm = name.parse().unwrap();
        let got_c = digest(alg, Scenario::Catchup, q);
        let got_s = digest(alg, Scenario::Slowdown, q);
        table.push_str(&format!(
            "    (\"{name}\", {q}, \"{got_c}\", \"{got_s}\"),\n"
        ));
        if got_c != want_c {
            failures.push(format!("{name} q={q} catchup: {got_c} != {want_c}"));
        }
        if got_s != want_s {
            failures.push(format!("{name} q={q} slowdown: {got_s} != {want_s}"));
        }
    }
    assert!(
        failures.is_empty(),
        "digests changed:\n{}\nthe table of this build:\n{table}",
        failures.join("\n")
    );
}

#[test]
fn the_digest_tells_runs_apart() {
    // A different seed or scenario must change the digest, or the guard
    // above would prove nothing.
    let a = digest(Algorithm::Ia2c, Scenario::Catchup, 0);
    assert_ne!(a, digest(Algorithm::Ia2c, Scenario::Slowdown, 0));
    assert_ne!(a, digest(Algorithm::Fprint, Scenario::Catchup, 0));
    assert_eq!(a, digest(Algorithm::Ia2c, Scenario::Catchup, 0));
}
