//! Reports of small hand-made run directories, checked against values
//! worked out by hand.

use super::*;
use std::path::Path;

/// What one hand-made run holds.
struct Spec<'a> {
    dir: &'a str,
    scenario: &'a str,
    vehicles: usize,
    algorithm: &'a str,
    seed: u64,
    quantize: u32,
    /// eval-test summary: reward, headway, velocity, collisions of 10.
    test: Option<(f64, Option<f64>, Option<f64>, usize)>,
    unseen: Option<f64>,
    /// comm.json bits per parameter (parameters sent when > 0).
    bits: f64,
}

fn eval_json(reward: f64, h: Option<f64>, v: Option<f64>, collisions: usize) -> String {
    let o = |x: Option<f64>| x.map(|x| x.to_string()).unwrap_or_else(|| "null".into());
    format!(
        r#"{{"summary": {{"reward": {reward}, "avg_headway": {}, "avg_velocity": {}, "collisions": {collisions}, "episodes": 10}},
           "episodes": [{{"seed": 2000, "init_factor": 2.0, "reward": {reward}, "collided": false, "steps": 600, "avg_headway": 20.0, "avg_velocity": 15.0}}]}}"#,
        o(h),
        o(v)
    )
}

fn write_run(root: &Path, s: &Spec) {
    let d = root.join(s.dir);
    std::fs::create_dir_all(&d).unwrap();
    std::fs::write(
        d.join("config.toml"),
        format!(
            "[env]\nscenario = \"{}\"\nvehicles = {}\ninit_range = [1.5, 2.5]\n\n[train]\nalgorithm = \"{}\"\nsteps = 1200\nseed = {}\n\n[consensus]\nquantize = {}\n",
            s.scenario, s.vehicles, s.algorithm, s.seed, s.quantize
        ),
    )
    .unwrap();
    // A rising curve, different per seed.
    let mut csv =
        String::from("step,episode,seed,reward,test_collided,train_reward,train_collided\n");
    for k in 1..=4u64 {
        csv.push_str(&format!(
            "{},{k},7,{},0,-1.0,0\n",
            300 * k,
            -400.0 + 50.0 * k as f64 + 10.0 * s.seed as f64
        ));
    }
    std::fs::write(d.join("train.csv"), csv).unwrap();
    if let Some((r, h, v, c)) = s.test {
        std::fs::write(d.join("eval-test.json"), eval_json(r, h, v, c)).unwrap();
    }
    if let Some(r) = s.unseen {
        std::fs::write(
            d.join("eval-unseen.json"),
            eval_json(r, Some(20.0), Some(15.0), 0),
        )
        .unwrap();
    }
    let params: u64 = if s.bits > 0.0 { 1000 } else { 0 };
    let bits = (s.bits * params as f64) as u64;
    std::fs::write(
        d.join("comm.json"),
        format!(
            r#"{{"bits_per_parameter": {}, "total_bits": {bits}, "total_bytes": {}, "parameters_sent": {params},
               "full_precision_bits": {}, "fraction_of_full_precision": {}, "messages": 2,
               "per_agent": [{{"agent": 0}}, {{"agent": 1}}],
               "per_link": [{{"from": 0, "to": 1, "messages": 1, "bytes": {}, "parameters": 500}},
                            {{"from": 1, "to": 0, "messages": 1, "bytes": {}, "parameters": 500}}],
               "step_messages": {{"message": "state", "floats_per_message": 1, "env_steps": 100,
                 "forward_messages": 100, "forward_bytes": 400, "gradient_messages": 0, "gradient_bytes": 0,
                 "bytes_per_agent_per_step": 2.0,
                 "per_link": [{{"from": 0, "to": 1, "forward_bytes": 200, "gradient_bytes": 0}},
                              {{"from": 1, "to": 0, "forward_bytes": 200, "gradient_bytes": 0}}]}},
               "total_bytes_per_agent_per_step": 0.0}}"#,
            s.bits,
            bits / 8,
            32 * params,
            s.bits / 32.0,
            bits / 16,
            bits / 16
        ),
    )
    .unwrap();
}

fn spec<'a>(dir: &'a str, algorithm: &'a str, seed: u64, quantize: u32, reward: f64) -> Spec<'a> {
    Spec {
        dir,
        scenario: "catchup",
        vehicles: 8,
        algorithm,
        seed,
        quantize,
        test: Some((reward, Some(20.0), Some(15.0), 0)),
        unseen: None,
        bits: 0.0,
    }
}

/// MACACC seeds 1-3 (rewards -10, -20, -30), QMACACC(1) seeds 1-2 (-40,
/// -40; 4 and 2 bits), FPrint seed 1 at N = 2, one broken run.
fn fixture(root: &Path) {
    let mut runs = vec![
        Spec {
            test: Some((-10.0, Some(20.0), Some(15.0), 1)),
            unseen: Some(-100.0),
            bits: 32.0,
            ..spec("m/s1", "macacc", 1, 0, 0.0)
        },
        Spec {
            test: Some((-20.0, Some(22.0), Some(16.0), 2)),
            unseen: Some(-200.0),
            bits: 32.0,
            ..spec("m/s2", "macacc", 2, 0, 0.0)
        },
        Spec {
            test: Some((-30.0, None, None, 10)),
            bits: 32.0,
            ..spec("m/s3", "macacc", 3, 0, 0.0)
        },
        Spec {
            bits: 4.0,
            ..spec("q/s1", "macacc", 1, 1, -40.0)
        },
        Spec {
            bits: 2.0,
            ..spec("q/s2", "macacc", 2, 1, -40.0)
        },
    ];
    runs.push(Spec {
        vehicles: 2,
        ..spec("f2/s1", "fprint", 1, 0, -5.0)
    });
    for r in &runs {
        write_run(root, r);
    }
    // Unclassifiable: no algorithm.
    std::fs::create_dir_all(root.join("broken")).unwrap();
    std::fs::write(
        root.join("broken/config.toml"),
        "[env]\nscenario = \"catchup\"\n",
    )
    .unwrap();
}

fn table<'a>(tabs: &'a [tables::Table], id: &str) -> &'a tables::Table {
    tabs.iter().find(|t| t.id == id).unwrap()
}

fn row<'a>(t: &'a tables::Table, label: &str) -> &'a Vec<String> {
    let col = t.header.iter().position(|h| h == "Algorithm").unwrap();
    t.rows
        .iter()
        .find(|r| r[col] == label)
        .unwrap_or_else(|| panic!("no {label} row in {}", t.id))
}

#[test]
fn tables_from_hand_made_runs() {
    let dir = tempfile::tempdir().unwrap();
    fixture(dir.path());
    let loaded = load::load_runs(dir.path()).unwrap();
    assert_eq!(loaded.runs.len(), 6);
    assert_eq!(loaded.notes.len(), 1);
    assert!(
        loaded.notes[0].starts_with("broken: skipped") && loaded.notes[0].contains("algorithm"),
        "{:?}",
        loaded.notes
    );
    let data = tables::Data::new(&loaded.runs);
    let tabs = tables::build(&data);

    // Table I: mean -20, sample std sqrt(((10)^2 + 0 + (10)^2) / 2) = 10.
    let t1 = table(&tabs, "table1-reward");
    let m = row(t1, "MACACC");
    assert_eq!(
        m[..9],
        [
            "catchup",
            "8",
            "MACACC",
            "3",
            "1200",
            "-20.00",
            "10.00",
            "1: -10.00; 2: -20.00; 3: -30.00",
            "-50.44"
        ]
    );
    // IA2C has no run: only the paper's value, and no training length.
    let ia2c = row(t1, "IA2C");
    assert_eq!(ia2c[3..], ["0", "-", "-", "-", "-", "-241.38"]);
    // Table II: headway over seeds that have one: (20 + 22) / 2 = 21;
    // velocity 15.5; collisions 1 + 2 + 10 of 30.
    let m2 = row(table(&tabs, "table2-metrics"), "MACACC");
    assert_eq!(
        m2[3..],
        [
            "3", "1200", "21.00", "19.91", "15.50", "15.32", "13/30", "0/50", "-", "-", "-", "-"
        ]
    );
    // The measures: the fixture's evaluations predate them ("-"), and the
    // OVM baseline is evaluated on their seed (2000) with the run's
    // platoon; in catchup the OVM amplifies the leader's disturbance down
    // the platoon (docs/measures.md), so its episode is not string-stable.
    let ms = table(&tabs, "measures");
    assert_eq!(row(ms, "MACACC")[3..6], ["0", "13/30", "-"]);
    let ovm = ms
        .rows
        .iter()
        .find(|r| r[0] == "catchup" && r[2] == measures::OVM_LABEL)
        .expect("an OVM row for catchup");
    assert_eq!(ovm[3..6], ["-", "0/1", "0/1"]);
    // Table III: two seeds: mean -150, std sqrt(2 * 50^2) = 70.71.
    let m3 = row(table(&tabs, "table3-unseen"), "MACACC");
    assert_eq!(
        m3[3..],
        [
            "2",
            "1200",
            "-150.00",
            "70.71",
            "1: -100.00; 2: -200.00",
            "-167.34"
        ]
    );
    // Quantization: QMACACC(1) -40 against MACACC -20: 50% of the
    // performance; bits (4 + 2) / 2 = 3, i.e. 9.375% of 32.
    let q = table(&tabs, "quantization");
    let q1 = row(q, "QMACACC(1)");
    assert_eq!(
        q1[2..],
        [
            "1",
            "QMACACC(1)",
            "2",
            "1200",
            "-40.00",
            "0.00",
            "50.00",
            "98.63",
            "3.00",
            "9.38",
            "12.50"
        ]
    );
    assert_eq!(row(q, "QMACACC(2)")[4..9], ["0", "-", "-", "-", "-"]);
    // Communication: MACACC sends 32 * 1000 / 8 = 4000 parameter bytes and
    // 400 step bytes over 2 agents and 100 steps; per link (2000 + 200) /
    // 100.
    let comm = table(&tabs, "communication");
    let c = row(comm, "MACACC");
    assert_eq!(c[3..], ["3", "22.00", "20.00", "2.00", "22.00", "32.00"]);
    // All seven algorithms are listed, "-" without runs; QMACACC(1) too.
    assert_eq!(comm.rows.len(), 8);
    assert_eq!(row(comm, "DIAL")[3..], ["0", "-", "-", "-", "-", "-"]);
    // Platoon size: FPrint only at N = 2, MACACC only at 8.
    let p = table(&tabs, "platoon-size");
    assert_eq!(p.header[2..], ["N = 2", "N = 8", "N = 12"]);
    assert_eq!(row(p, "FPrint")[2..], ["-5.00 ± - (1)", "-", "-"]);
    assert_eq!(row(p, "MACACC")[2..], ["-", "-20.00 ± 10.00 (3)", "-"]);
    // Every group is listed once.
    assert_eq!(table(&tabs, "groups").rows.len(), 3);
}

/// A catchup IA2C run in the per-environment layout (`[cacc]`), with a
/// test evaluation and nothing else (no curve, no comm.json).
fn write_bare_ia2c(root: &Path, dir: &str, seed: u64, reward: f64) {
    let d = root.join(dir);
    std::fs::create_dir_all(&d).unwrap();
    std::fs::write(
        d.join("config.toml"),
        format!("environment = \"cacc\"\n[cacc]\nscenario = \"catchup\"\nvehicles = 8\n[train]\nalgorithm = \"ia2c\"\nseed = {seed}\n"),
    )
    .unwrap();
    std::fs::write(d.join("eval-test.json"), eval_json(reward, None, None, 0)).unwrap();
}

#[test]
fn hand_made_eval_json_counts_as_test_and_layouts_group_together() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    write_run(
        root,
        &Spec {
            test: None,
            ..spec("a", "ia2c", 1, 0, 0.0)
        },
    );
    std::fs::write(root.join("a/eval.json"), eval_json(-7.0, None, None, 0)).unwrap();
    // The per-environment layout, same configuration, another seed.
    write_bare_ia2c(root, "b", 2, -9.0);
    let loaded = load::load_runs(root).unwrap();
    let data = tables::Data::new(&loaded.runs);
    let tabs = tables::build(&data);
    // Run "b" has no train.csv: its training length is not known.
    assert_eq!(
        row(table(&tabs, "table1-reward"), "IA2C")[3..6],
        ["2", "1200, 1 unknown", "-8.00"]
    );
}

#[test]
fn a_seed_run_twice_under_differently_spelled_configs_counts_once() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    // Seed 1 in the [env] layout (test only), seed 2 likewise.
    write_run(root, &spec("a/s1", "ia2c", 1, 0, -7.0));
    write_run(root, &spec("a/s2", "ia2c", 2, 0, -9.0));
    // Seed 1 again in the per-environment layout, with one more
    // evaluation: the same group and seed, so it replaces a/s1.
    write_bare_ia2c(root, "b/s1", 1, -7.0);
    write_bare_ia2c(root, "c/s1", 1, -11.0);
    std::fs::write(
        root.join("b/s1/eval-unseen.json"),
        eval_json(-70.0, None, None, 0),
    )
    .unwrap();
    let loaded = load::load_runs(root).unwrap();
    assert_eq!(loaded.runs.len(), 4);
    let data = tables::Data::new(&loaded.runs);
    let g = &data.groups[0];
    assert_eq!(data.groups.len(), 1);
    let dirs: Vec<_> = g
        .runs
        .iter()
        .map(|r| r.dir.strip_prefix(root).unwrap())
        .collect();
    assert_eq!(dirs, [Path::new("b/s1"), Path::new("a/s2")]);
    // Two seeds: mean of -7 and -9; not three or four rows.
    let tabs = tables::build(&data);
    assert_eq!(row(table(&tabs, "table1-reward"), "IA2C")[3], "2");
    assert_eq!(row(table(&tabs, "table1-reward"), "IA2C")[5], "-8.00");
    // One note per run left out; the copy whose reward differs says so.
    assert_eq!(data.notes.len(), 2, "{:?}", data.notes);
    let a = data.notes.iter().find(|n| n.contains("a/s1")).unwrap();
    assert!(
        a.contains("the same test reward") && a.contains("b/s1"),
        "{a}"
    );
    let c = data.notes.iter().find(|n| n.contains("c/s1")).unwrap();
    assert!(c.contains("a different test reward (-11 against -7"), "{c}");
}

fn read_all(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    for sub in ["", "tables", "figures"] {
        let mut names: Vec<_> = std::fs::read_dir(dir.join(sub))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.is_file())
            .collect();
        names.sort();
        for p in names {
            out.push((
                p.strip_prefix(dir).unwrap().display().to_string(),
                std::fs::read(&p).unwrap(),
            ));
        }
    }
    out
}

#[test]
fn reports_are_identical_and_figures_are_real_pngs() {
    let runs = tempfile::tempdir().unwrap();
    fixture(runs.path());
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let wa = write_report(runs.path(), a.path()).unwrap();
    write_report(runs.path(), b.path()).unwrap();
    let (fa, fb) = (read_all(a.path()), read_all(b.path()));
    let names: Vec<&str> = fa.iter().map(|f| f.0.as_str()).collect();
    for want in [
        "report.md",
        "report.html",
        "tables/table1-reward.csv",
        "tables/quantization.csv",
        "figures/train-catchup.png",
        "figures/train-catchup.svg",
        "figures/table1-catchup.png",
        "figures/quant-bits-catchup.png",
    ] {
        assert!(names.contains(&want), "{want} missing from {names:?}");
    }
    assert_eq!(
        names.iter().filter(|n| n.ends_with(".png")).count(),
        wa.figures
    );
    // Bit-identical, file by file (the report names the source directory,
    // the same in both).
    assert_eq!(fa, fb);
    for (name, bytes) in fa.iter().filter(|f| f.0.ends_with(".png")) {
        let dec = png::Decoder::new(std::io::Cursor::new(bytes.as_slice()));
        let mut r = dec.read_info().unwrap_or_else(|e| panic!("{name}: {e}"));
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        assert_eq!(
            (info.width, info.height),
            (figures::WIDTH, figures::HEIGHT),
            "{name}"
        );
        let px = &buf[..info.buffer_size()];
        // Not blank: a real share of non-white pixels, and coloured ones
        // (series), not only black axes and text.
        let pixels: Vec<&[u8]> = px.chunks(3).collect();
        let non_white = pixels.iter().filter(|p| p[..] != [255u8, 255, 255]).count();
        let coloured = pixels
            .iter()
            .filter(|p| p[0].abs_diff(p[1]) > 40 || p[1].abs_diff(p[2]) > 40)
            .count();
        assert!(
            non_white > pixels.len() / 100,
            "{name}: {non_white} non-white pixels"
        );
        assert!(coloured > 200, "{name}: {coloured} coloured pixels");
    }
    // CSV agrees with the table: the MACACC row of Table I.
    let csv = std::fs::read_to_string(a.path().join("tables/table1-reward.csv")).unwrap();
    assert!(
        csv.starts_with(
            "Scenario,Vehicles,Algorithm,Seeds,Steps,Reward (mean),Std,Per seed,Paper\n"
        ),
        "{csv}"
    );
    assert!(
        csv.contains(
            "catchup,8,MACACC,3,1200,-20.00,10.00,1: -10.00; 2: -20.00; 3: -30.00,-50.44\n"
        ),
        "{csv}"
    );
}

#[test]
fn html_is_self_contained_with_tables_and_figures() {
    let runs = tempfile::tempdir().unwrap();
    fixture(runs.path());
    let out = tempfile::tempdir().unwrap();
    let w = write_report(runs.path(), out.path()).unwrap();
    let text = std::fs::read_to_string(out.path().join("report.html")).unwrap();
    let doc = scraper::Html::parse_document(&text);
    let sel = |s: &str| scraper::Selector::parse(s).unwrap();
    assert!(doc.errors.is_empty(), "HTML parse errors: {:?}", doc.errors);
    // One <table> per table with rows; every table has a section.
    let loaded = load::load_runs(runs.path()).unwrap().runs;
    let data = tables::Data::new(&loaded);
    let mut tabs = tables::build(&data);
    tabs.extend(study::tables(&data));
    tabs.extend(super::windows::tables(&data));
    tabs.extend(super::gaps::tables(&data, None).0);
    let with_rows = tabs.iter().filter(|t| !t.rows.is_empty()).count();
    assert_eq!(doc.select(&sel("table")).count(), with_rows);
    assert_eq!(doc.select(&sel("section")).count(), tabs.len());
    // The Table I cell of MACACC's mean.
    let t1 = doc
        .select(&sel("section#table1-reward td"))
        .map(|td| td.text().collect::<String>())
        .collect::<Vec<_>>();
    assert!(t1.contains(&"-20.00".to_string()), "{t1:?}");
    // Every figure inline as SVG, with a caption.
    assert_eq!(doc.select(&sel("figure svg")).count(), w.figures);
    assert_eq!(doc.select(&sel("figure figcaption")).count(), w.figures);
    // Nothing runs, nothing is fetched.
    for bad in [
        "script", "link", "img", "iframe", "object", "embed", "[src]", "[href]", "[onload]",
    ] {
        assert_eq!(doc.select(&sel(bad)).count(), 0, "found {bad}");
    }
    assert!(!text.contains("http://") && !text.contains("https://") && !text.contains("url("));
    // The skipped run's note is in the page.
    assert!(text.contains("broken: skipped"));
}

#[test]
fn a_directory_without_runs_reports_empty_tables() {
    let runs = tempfile::tempdir().unwrap();
    let out = tempfile::tempdir().unwrap();
    let w = write_report(runs.path(), out.path()).unwrap();
    assert_eq!((w.runs, w.figures), (0, 0));
    let md = std::fs::read_to_string(out.path().join("report.md")).unwrap();
    assert_eq!(md.matches("No data for this table").count(), w.tables);
    assert!(md.contains("no run directory"));
    assert!(write_report(&runs.path().join("missing"), out.path()).is_err());
}

/// A headless Chromium screenshot of report.html is not blank (skipped
/// when no Chromium is installed: it is not a required component).
#[test]
fn chromium_renders_the_html() {
    let Some(browser) = [
        "chromium",
        "chromium-headless-shell",
        "chromium-browser",
        "google-chrome",
    ]
    .into_iter()
    .find(|b| {
        std::process::Command::new(b)
            .arg("--version")
            .output()
            .is_ok_and(|o| o.status.success())
    }) else {
        eprintln!("skipped: no chromium installed");
        return;
    };
    let runs = tempfile::tempdir().unwrap();
    fixture(runs.path());
    let out = tempfile::tempdir().unwrap();
    write_report(runs.path(), out.path()).unwrap();
    let profile = tempfile::tempdir().unwrap();
    let shot = out.path().join("shot.png");
    let status = std::process::Command::new(browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--window-size=1200,2000",
        ])
        .arg(format!("--user-data-dir={}", profile.path().display()))
        .arg(format!("--screenshot={}", shot.display()))
        .arg(format!(
            "file://{}",
            out.path().join("report.html").display()
        ))
        .output()
        .unwrap();
    assert!(
        shot.is_file(),
        "no screenshot: {}",
        String::from_utf8_lossy(&status.stderr)
    );
    let bytes = std::fs::read(&shot).unwrap();
    let mut r = png::Decoder::new(std::io::Cursor::new(bytes.as_slice()))
        .read_info()
        .unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).unwrap();
    let px = &buf[..info.buffer_size()];
    let step = info.color_type.samples();
    let non_white = px
        .chunks(step)
        .filter(|p| p[..3] != [255, 255, 255])
        .count();
    assert!(
        non_white > px.len() / step / 200,
        "screenshot is blank: {non_white} non-white pixels"
    );
}

/// An ATSC run: 30 training episodes with reward -700 + k (k = 1..30),
/// a sampled evaluation and a sweep state with the training time.
fn write_atsc_run(root: &Path, dir: &str, algorithm: &str, seed: u64, offset: f64) {
    let d = root.join(dir);
    std::fs::create_dir_all(&d).unwrap();
    std::fs::write(
        d.join("config.toml"),
        format!(
            "environment = \"atsc\"\n\n[env]\nscenario = \"catchup\"\nvehicles = 8\n\n[train]\nalgorithm = \"{algorithm}\"\nsteps = 21600\nseed = {seed}\n\n[consensus]\neps_c = 0.001\n\n[atsc]\nepisode_steps = 720\n"
        ),
    )
    .unwrap();
    let mut csv =
        String::from("step,episode,seed,reward,test_collided,train_reward,train_collided\n");
    for k in 1..=30u64 {
        let r = -700.0 + k as f64 + offset;
        csv.push_str(&format!("{},{k},{},{r},0,{r},0\n", 720 * k, seed + k - 1));
    }
    std::fs::write(d.join("train.csv"), csv).unwrap();
    std::fs::write(
        d.join("eval-test.json"),
        format!(
            r#"{{"summary": {{"reward": {}, "avg_queue": 2.5, "avg_wait_s": 40.0, "avg_trip_delay_s": {},
                 "avg_trip_duration_s": 300.0, "arrived": 1000.0, "episodes": 2, "sampled": true}},
               "episodes": [{{"seed": 10000, "reward": -500.0, "steps": 720, "seconds": 3600, "avg_queue": 2.5,
                 "avg_wait_s": 40.0, "arrived": 1000, "avg_trip_duration_s": 300.0, "avg_trip_delay_s": 100.0,
                 "avg_trip_wait_s": 50.0}}]}}"#,
            -500.0 + offset,
            100.0 + offset
        ),
    )
    .unwrap();
    std::fs::write(
        d.join("sweep-state.json"),
        format!(
            r#"{{"phase": "done", "stage": "done", "train_done": true, "attempts": 2, "host": "h", "pid": 1,
               "updated": 0, "seconds": {{"train": {}, "eval-test": 30.0}}}}"#,
            3600.0 + 1800.0 * offset
        ),
    )
    .unwrap();
}

#[test]
fn the_atsc_table_has_curve_ends_metrics_and_the_references() {
    let runs = tempfile::tempdir().unwrap();
    write_atsc_run(runs.path(), "atsc/ia2c-1", "ia2c", 1, 0.0);
    write_atsc_run(runs.path(), "atsc/ia2c-2", "ia2c", 2, 2.0);
    write_atsc_run(runs.path(), "atsc/macacc-1", "macacc", 1, 0.0);
    // The training's own timing file wins over the sweep's state (3600 s
    // here); a damaged one is ignored (IA2C seed 2 keeps its 7200 s).
    let timing = |run: &str, text: &str| {
        std::fs::write(runs.path().join(run).join("timing.json"), text).unwrap()
    };
    timing(
        "atsc/macacc-1",
        r#"{"step": 21600, "train_seconds": 5400.0}"#,
    );
    timing("atsc/ia2c-2", "{not json");
    // A run timed only from step 14400 on: 1000 s, below the sweep's 3600 s,
    // which is then shown; the step is named.
    write_atsc_run(runs.path(), "atsc/dial-1", "dial", 1, 0.0);
    timing(
        "atsc/dial-1",
        r#"{"step": 21600, "train_seconds": 1000.0, "from_step": 14400}"#,
    );
    let out = tempfile::tempdir().unwrap();
    let w = write_report(runs.path(), out.path()).unwrap();
    assert_eq!(w.runs, 4);
    let csv = std::fs::read_to_string(out.path().join("tables/atsc.csv")).unwrap();
    let rows: Vec<Vec<&str>> = csv.lines().map(|l| l.split(',').collect()).collect();
    let row = |label: &str| {
        rows.iter()
            .find(|r| r[0] == label)
            .unwrap_or_else(|| panic!("{label} missing from\n{csv}"))
            .clone()
    };
    // IA2C: seeds 1 and 2 (offsets 0 and 2). First 10 episodes: mean of
    // -699..-690 = -694.5, then +1 for the mean over the two seeds; last
    // 10: mean of -679..-670 = -674.5, +1. Reference: -520. Eval reward
    // (-500 + -498) / 2; trip delay (100 + 102) / 2; wall time
    // (3600 + 7200) / 2 s = 1.5 h.
    assert_eq!(
        row("IA2C"),
        [
            "IA2C", "2", "21600", "30", "-693.50", "-673.50", "-520.00", "-499.00", "sampled",
            "2.50", "40.00", "101.00", "1000.00", "1.50", "0"
        ]
    );
    let d = row("DIAL");
    assert_eq!((d[13], d[14]), ("1.00", "14400"));
    // MACACC: no reference value; 5400 s = 1.5 h from timing.json.
    let m = row("MACACC");
    assert_eq!(
        (m[1], m[4], m[5], m[6], m[13]),
        ("1", "-694.50", "-674.50", "-", "1.50")
    );
    // Algorithms with a reference but no run still show it.
    assert_eq!(row("NeurComm")[1..7], ["0", "-", "-", "-", "-", "-390.00"]);
    assert_eq!(row("NeurComm").len(), 15);
    // The platoon's tables stay free of grid runs.
    let t1 = std::fs::read_to_string(out.path().join("tables/table1-reward.csv")).unwrap();
    assert!(!t1.contains("atsc"), "{t1}");
    // The training curve figure of the grid exists.
    assert!(out.path().join("figures/train-atsc.png").is_file());
}

#[test]
fn results_markdown_links_into_the_report_directory() {
    let runs = tempfile::tempdir().unwrap();
    fixture(runs.path());
    write_atsc_run(runs.path(), "atsc/ia2c-1", "ia2c", 1, 0.0);
    let repo = tempfile::tempdir().unwrap();
    let out = repo.path().join("results");
    let atsc_only = runs.path().join("atsc");
    let results = repo.path().join("RESULTS.md");
    write_report_from(&[runs.path(), &atsc_only], &out, Some(&results)).unwrap();
    let md = std::fs::read_to_string(&results).unwrap();
    assert!(md.starts_with("# Results\n"), "{}", &md[..80]);
    assert!(md.contains("(results/figures/train-catchup.png)"));
    assert!(md.contains("(`results/tables/atsc.csv`)"));
    assert!(!md.contains("](figures/"));
    // The body is report.md's, with the links moved.
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    let body = |s: &str| s.split_once("Made by").unwrap().1.replace("results/", "");
    assert_eq!(body(&md), body(&report));
    // The run found under both directories counts once, and both sources
    // are named.
    assert!(md.contains(&atsc_only.display().to_string()));
}

/// Every table that sets our numbers beside the paper's.
const PAPER_TABLES: [&str; 5] = [
    "table1-reward",
    "table2-metrics",
    "table3-unseen",
    "table4-unseen-metrics",
    "quantization",
];

/// The value of column `col` in `label`'s row of table `id`.
fn cell<'a>(tabs: &'a [tables::Table], id: &str, label: &str, col: &str) -> &'a str {
    let t = table(tabs, id);
    let c = t
        .header
        .iter()
        .position(|h| h == col)
        .unwrap_or_else(|| panic!("{id} has no {col} column: {:?}", t.header));
    &row(t, label)[c]
}

#[test]
fn tables_beside_the_paper_show_each_groups_training_length() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    // A short run (a `reproduce --steps 600` look): its curve ends at 600.
    let short = |dir: &str, algorithm: &str, seed: u64, last: u64| {
        write_run(
            root,
            &Spec {
                unseen: Some(-90.0),
                ..spec(dir, algorithm, seed, 0, -50.0)
            },
        );
        let csv = format!(
            "step,episode,seed,reward,test_collided,train_reward,train_collided\n\
             300,1,1,-400,0,-1,0\n{last},2,1,-350,0,-1,0\n"
        );
        std::fs::write(root.join(dir).join("train.csv"), csv).unwrap();
    };
    short("m/s1", "macacc", 1, 600);
    // Seeds of one group that stopped at different steps show the range.
    short("c/s1", "consensus", 1, 600);
    short("c/s2", "consensus", 2, 780);
    write_run(root, &spec("q/s1", "macacc", 1, 1, -60.0));
    let loaded = load::load_runs(root).unwrap();
    let data = tables::Data::new(&loaded.runs);
    let tabs = tables::build(&data);
    for id in PAPER_TABLES {
        let t = table(&tabs, id);
        let steps = t.header.iter().position(|h| h == "Steps");
        let paper = t.header.iter().position(|h| h.starts_with("Paper"));
        assert!(
            matches!((steps, paper), (Some(s), Some(p)) if s < p),
            "{id}: {:?}",
            t.header
        );
        assert!(t.caption.contains("after 1M steps"), "{id}: {}", t.caption);
    }
    for id in ["table1-reward", "table2-metrics", "table3-unseen"] {
        assert_eq!(cell(&tabs, id, "MACACC", "Steps"), "600", "{id}");
    }
    assert_eq!(
        cell(&tabs, "table1-reward", "ConseNet", "Steps"),
        "600 to 780"
    );
    // The fixture's curve of QMACACC(1) ends at 4 * 300.
    assert_eq!(cell(&tabs, "quantization", "QMACACC(1)", "Steps"), "1200");
    assert_eq!(cell(&tabs, "quantization", "MACACC", "Steps"), "600");
    // Rows with only the paper's value have no length of ours.
    assert_eq!(cell(&tabs, "table1-reward", "DIAL", "Steps"), "-");
    assert_eq!(cell(&tabs, "table2-metrics", "DIAL", "Steps"), "-");
    // The CSV carries the column too.
    let out = tempfile::tempdir().unwrap();
    write_report(root, out.path()).unwrap();
    let csv = std::fs::read_to_string(out.path().join("tables/table1-reward.csv")).unwrap();
    let head = csv.lines().next().unwrap();
    assert!(
        head.starts_with("Scenario,Vehicles,Algorithm,Seeds,Steps,"),
        "{head}"
    );
    assert!(csv.contains("catchup,8,MACACC,1,600,-50.00,"), "{csv}");
}

#[test]
fn a_report_of_platoon_runs_only_has_no_atsc_table() {
    let runs = tempfile::tempdir().unwrap();
    fixture(runs.path());
    let out = tempfile::tempdir().unwrap();
    let w = write_report(runs.path(), out.path()).unwrap();
    assert!(!out.path().join("tables/atsc.csv").exists());
    let md = std::fs::read_to_string(out.path().join("report.md")).unwrap();
    assert!(!md.contains("Traffic-signal control"), "{md}");
    let html = std::fs::read_to_string(out.path().join("report.html")).unwrap();
    assert!(!html.contains("id=\"atsc\""));
    // The platoon's eight tables (the measures one included), the list of
    // groups, the two study tables, the learning windows and the
    // paper-gaps table, nothing more.
    assert_eq!(w.tables, 13);
    let csvs = std::fs::read_dir(out.path().join("tables"))
        .unwrap()
        .count();
    assert_eq!(csvs, 13);
    // One grid run brings the table back.
    write_atsc_run(runs.path(), "atsc/ia2c-1", "ia2c", 1, 0.0);
    let w = write_report(runs.path(), out.path()).unwrap();
    assert_eq!(w.tables, 14);
    assert!(out.path().join("tables/atsc.csv").is_file());
}

#[test]
fn the_sequential_colour_map_by_hand() {
    use figures::sequential;
    let rgb = |c: plotters::style::RGBColor| (c.0, c.1, c.2);
    assert_eq!(rgb(sequential(0.0)), (68, 1, 84));
    assert_eq!(rgb(sequential(0.5)), (33, 145, 140));
    assert_eq!(rgb(sequential(1.0)), (253, 231, 37));
    // Halfway to the middle: (68 + 33) / 2 = 50.5 rounds to 51.
    assert_eq!(rgb(sequential(0.25)), (51, 73, 112));
    // Out of range and NaN are clamped.
    assert_eq!(rgb(sequential(7.0)), (253, 231, 37));
    assert_eq!(rgb(sequential(f64::NAN)), (68, 1, 84));
}

#[test]
fn panels_and_heatmaps_draw_real_deterministic_images() {
    let panels = figures::Figure {
        id: "p".into(),
        title: "panels".into(),
        caption: String::new(),
        x_label: "Time [s]".into(),
        y_label: String::new(),
        kind: figures::Kind::Panels {
            panels: (0..2)
                .map(|k| figures::Panel {
                    y_label: format!("panel {k}"),
                    lines: (0..3)
                        .map(|i| {
                            let pts = (0..50)
                                .map(|t| (t as f64, (t * (i + 1) + k) as f64))
                                .collect();
                            (format!("vehicle {}", i + 1), pts)
                        })
                        .collect(),
                    refs: vec![("ref".into(), 10.0)],
                })
                .collect(),
        },
    };
    let heat = figures::Figure {
        id: "h".into(),
        title: "heatmap".into(),
        caption: String::new(),
        x_label: "Time [s]".into(),
        y_label: "Intersection".into(),
        kind: figures::Kind::Heatmap {
            rows: (1..=25).map(|i| format!("nt{i}")).collect(),
            x: (0..60).map(|t| 5.0 * t as f64).collect(),
            values: (0..25)
                .map(|r| (0..60).map(|t| ((r * t) % 7) as f64).collect())
                .collect(),
            value_label: "Queue".into(),
        },
    };
    for (f, size) in [(&panels, (900, 620)), (&heat, (900, 690))] {
        assert_eq!(figures::size(f), size);
        let png = figures::png(f).unwrap();
        assert_eq!(png, figures::png(f).unwrap(), "{}", f.id);
        let dec = png::Decoder::new(std::io::Cursor::new(png.as_slice()));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), size);
        let px: Vec<&[u8]> = buf[..info.buffer_size()].chunks(3).collect();
        let coloured = px
            .iter()
            .filter(|p| p[0].abs_diff(p[1]) > 40 || p[1].abs_diff(p[2]) > 40)
            .count();
        assert!(coloured > px.len() / 50, "{}: {coloured}", f.id);
        let svg = figures::svg(f).unwrap();
        assert!(svg.contains(&f.title), "{}", f.id);
    }
}

/// An evaluation over a channel: the evaluate command's file with the
/// channel it ran over.
fn channel_eval_json(reward: f64, collisions: usize, p: f64) -> String {
    format!(
        r#"{{"summary": {{"reward": {reward}, "avg_headway": 20.0, "avg_velocity": 15.0, "collisions": {collisions}, "episodes": 10}},
           "episodes": [], "channel": {{"loss": {{"model": "independent", "p": {p}}}}}}}"#
    )
}

#[test]
fn the_channel_tables_hold_each_groups_mean_and_its_change_from_the_perfect_channel() {
    let dir = tempfile::tempdir().unwrap();
    // MACACC seeds 1, 2: test -10, -20; 30 % loss -16, -30 (2 and 3 of 10
    // episodes collide); 50 % loss only seed 1: -40.
    for (d, seed, test, lossy, coll, half) in [
        ("m/s1", 1, -10.0, -16.0, 2, Some(-40.0)),
        ("m/s2", 2, -20.0, -30.0, 3, None),
    ] {
        write_run(dir.path(), &spec(d, "macacc", seed, 0, test));
        let run = dir.path().join(d);
        std::fs::write(
            run.join("eval-iid30.json"),
            channel_eval_json(lossy, coll, 0.3),
        )
        .unwrap();
        if let Some(h) = half {
            std::fs::write(run.join("eval-iid50.json"), channel_eval_json(h, 10, 0.5)).unwrap();
        }
    }
    // A run without channel evaluations has no row.
    write_run(dir.path(), &spec("i/s1", "ia2c", 1, 0, -7.0));
    let loaded = load::load_all(&[dir.path()]).unwrap();
    let data = tables::Data::new(&loaded.runs);
    let tabs = channel::tables(&data);
    let t = table(&tabs, "channel-reward");
    assert_eq!(
        t.header[4..],
        ["test: perfect", "iid30: 30% loss", "iid50: 50% loss"]
    );
    assert_eq!(t.rows.len(), 1);
    let r = row(t, "MACACC");
    // Means: test (-10 - 20) / 2 = -15; 30 %: (-16 - 30) / 2 = -23, a
    // change of -8; 50 %: -40 from one seed, -25 from the perfect mean.
    assert_eq!(r[3], "2");
    assert_eq!(r[4], "-15.00");
    assert_eq!(r[5], "-23.00 (-8.00)");
    assert_eq!(r[6], "-40.00 (-25.00)");
    let c = row(table(&tabs, "channel-collisions"), "MACACC");
    assert_eq!(c[4..], ["0/20", "5/20", "10/10"]);
    // One figure pair per scenario and loss model; x in percent.
    let figs = channel::figures(&data);
    let ids: Vec<&str> = figs.iter().map(|f| f.id.as_str()).collect();
    assert_eq!(
        ids,
        [
            "channel-catchup-iid-reward",
            "channel-catchup-iid-collisions"
        ]
    );
    let figures::Kind::Curves { series } = &figs[0].kind else {
        panic!("not curves")
    };
    let xs: Vec<f64> = series[0].points.iter().map(|p| p.0).collect();
    assert_eq!(xs, [0.0, 30.0, 50.0]);
    // The band is the seeds' range: -30..-16 at 30 %.
    assert_eq!(series[0].points[1], (30.0, -23.0, -30.0, -16.0));
}
