//! The `macacc simulate` / `macacc config` command line, bad input included.

use std::path::Path;
use std::process::{Command, Output};

fn macacc(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_macacc"))
        .args(args)
        .output()
        .expect("the macacc binary runs")
}

fn write(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.display().to_string()
}

fn sim(dir: &Path, actions: &str, n: &str, factor: &str) -> (Output, std::path::PathBuf) {
    let act = write(dir, "act.txt", actions);
    let out = dir.join("out.csv");
    let o = macacc(&[
        "simulate",
        "--scenario",
        "catchup",
        "--vehicles",
        n,
        "--init-factor",
        factor,
        "--actions",
        &act,
        "--output",
        out.to_str().unwrap(),
    ]);
    (o, out)
}

/// A failed run: non-zero exit, a one-line message containing `needle`, no
/// output file, no panic.
fn assert_clean_failure(o: &Output, out: &Path, needle: &str) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "expected failure, stderr: {err}");
    assert!(err.contains(needle), "{needle:?} not in {err:?}");
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(!out.exists());
}

#[test]
fn simulate_writes_the_trajectory() {
    let dir = tempfile::tempdir().unwrap();
    let (o, out) = sim(dir.path(), "3,0\n0,0\n1,1\n", "2", "2");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    // It says what it wrote.
    assert_eq!(
        err.trim_end(),
        format!("wrote 3 steps of 2 agents to {}", out.display())
    );
    let csv = std::fs::read_to_string(out).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 5);
    assert!(lines[0].starts_with("step,h_1,h_2,v_1,v_2,u_1,u_2,r_1,r_2,o_1_1"));
    // First step by hand: h_1 = 40 + 0.05*(30 - 30.25), v_1 = 15.25.
    let row: Vec<f64> = lines[2].split(',').map(|x| x.parse().unwrap()).collect();
    assert!((row[1] - 39.9875).abs() < 1e-12 && (row[3] - 15.25).abs() < 1e-12);
}

#[test]
fn simulate_rejects_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (o, out) = sim(d, "0,1\n0,4\n", "2", "2");
    assert_clean_failure(&o, &out, "line 2");
    let (o, out) = sim(d, "0,1\n0,1\n0\n", "2", "2");
    assert_clean_failure(&o, &out, "line 3");
    for f in ["nan", "0", "-1", "inf"] {
        let (o, out) = sim(d, "0,1\n", "2", f);
        assert_clean_failure(&o, &out, "init-factor");
    }
    let (o, out) = sim(d, "0\n", "0", "2");
    assert_clean_failure(&o, &out, "vehicles");
    let out = d.join("x.csv");
    let o = macacc(&[
        "simulate",
        "--vehicles",
        "2",
        "--init-factor",
        "2",
        "--actions",
        d.join("missing.txt").to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &out, "missing.txt");
}

#[test]
fn config_prints_a_loadable_default_and_rejects_bad_files() {
    let o = macacc(&["config"]);
    assert!(o.status.success());
    let text = String::from_utf8(o.stdout).unwrap();
    assert!(text.contains("[env]") && text.contains("dt = 0.1"));
    let dir = tempfile::tempdir().unwrap();
    let good = write(dir.path(), "good.toml", &text);
    assert!(macacc(&["config", "--config", &good]).status.success());
    let bad = write(dir.path(), "bad.toml", "[env]\nu_min = 5.0\n");
    let o = macacc(&["config", "--config", &bad]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("env.u_min"), "{err}");
}

#[test]
fn negative_quantize_is_a_range_error_not_an_unknown_flag() {
    for bad in ["-1", "65537"] {
        let o = macacc(&["config", "--quantize", bad]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{err}");
        assert!(
            err.contains(&format!(
                "invalid value '{bad}' for '--quantize <N>': must be an integer in 0..=65536"
            )),
            "{err}"
        );
        assert!(!err.contains("unexpected argument"), "{err}");
    }
    let o = macacc(&["config", "--quantize", "4"]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("quantize = 4"));
}

#[test]
fn toml_errors_keep_their_lines() {
    let dir = tempfile::tempdir().unwrap();
    let bad = write(dir.path(), "bad.toml", "[train]\nsteps = 5\nseed = \"x\"\n");
    let o = macacc(&["config", "--config", &bad]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    let lines: Vec<&str> = err.lines().collect();
    // The parser's caret sits under the bad value on a line of its own.
    assert!(
        lines[0].starts_with("error: invalid config ") && lines[0].ends_with("bad.toml:"),
        "{err}"
    );
    let at = lines
        .iter()
        .position(|l| l.contains("seed = \"x\""))
        .expect("the source line");
    assert_eq!(lines[at + 1].find('^'), lines[at].find('"'), "{err}");
}

#[test]
fn consenet_is_the_papers_name_of_consensus() {
    let o = macacc(&["config", "--algorithm", "consenet"]);
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stdout).contains("algorithm = \"consensus\""));
    let dir = tempfile::tempdir().unwrap();
    let file = write(dir.path(), "c.toml", "[train]\nalgorithm = \"consenet\"\n");
    let o = macacc(&["config", "--config", &file]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = macacc(&["config", "--algorithm", "conse"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("consenet"), "{err}");
}

#[test]
fn simulate_checks_its_request() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let act = write(d, "act.txt", "0,0\n");
    let out = d.join("o.csv");
    let o = macacc(&[
        "simulate",
        "--vehicles",
        "2",
        "--actions",
        &act,
        "--output",
        out.to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &out, "--init-factor is required for the platoon (cacc)");
    let o = macacc(&[
        "simulate",
        "--vehicles",
        "2",
        "--init-factor",
        "2",
        "--seed",
        "3",
        "--actions",
        &act,
        "--output",
        out.to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &out, "--seed is a traffic-grid (atsc) setting");
    let o = macacc(&[
        "simulate",
        "--env",
        "atsc",
        "--seed",
        "2147483648",
        "--actions",
        &act,
        "--output",
        out.to_str().unwrap(),
    ]);
    assert_clean_failure(
        &o,
        &out,
        "--seed 2147483648 is out of range: SUMO takes seeds in 0..=2147483647",
    );
    let o = macacc(&[
        "simulate",
        "--env",
        "atsc",
        "--seed",
        "1",
        "--vehicles",
        "3",
        "--actions",
        &act,
        "--output",
        out.to_str().unwrap(),
    ]);
    assert_clean_failure(&o, &out, "--vehicles is a platoon setting");
    let o = macacc(&[
        "simulate",
        "--vehicles",
        "2",
        "--init-factor",
        "2",
        "--actions",
        &act,
        "--output",
        d.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("is a directory"),
        "{err}"
    );
}

#[test]
fn simulate_plots_the_trajectory_the_same_every_time() {
    let dir = tempfile::tempdir().unwrap();
    let act = write(dir.path(), "act.txt", &"3,3,3\n".repeat(50));
    let run = |plot: &str| {
        let out = dir.path().join("out.csv");
        let plot = dir.path().join(plot);
        let o = macacc(&[
            "simulate",
            "--vehicles",
            "3",
            "--init-factor",
            "2",
            "--actions",
            &act,
            "--output",
            out.to_str().unwrap(),
            "--plot",
            plot.to_str().unwrap(),
        ]);
        (o, plot)
    };
    let (o, a) = run("a.png");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (_, b) = run("b.png");
    let (pa, pb) = (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    assert_eq!(pa, pb, "the same trajectory draws the same bytes");
    let dec = png::Decoder::new(std::io::Cursor::new(pa.as_slice()));
    let mut r = dec.read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).unwrap();
    // Three stacked panels: 900 wide, 3 * 280 + 60 high.
    assert_eq!((info.width, info.height), (900, 900));
    let px: Vec<&[u8]> = buf[..info.buffer_size()].chunks(3).collect();
    let coloured = px
        .iter()
        .filter(|p| p[0].abs_diff(p[1]) > 40 || p[1].abs_diff(p[2]) > 40)
        .count();
    assert!(coloured > 1000, "{coloured} coloured pixels");
    let (o, s) = run("t.svg");
    assert!(o.status.success());
    let svg = std::fs::read_to_string(s).unwrap();
    for label in [
        "Headway [m]",
        "Speed [m/s]",
        "Acceleration",
        "vehicle 3",
        "h_c",
    ] {
        assert!(svg.contains(label), "{label} not in the SVG");
    }
    // Only PNG and SVG, checked before anything is written.
    let (o, _) = run("t.jpg");
    assert_clean_failure(
        &o,
        &dir.path().join("t.jpg"),
        "allowed a file ending in .png or .svg",
    );
}
