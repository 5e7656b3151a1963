//! The traffic grid's replay in sumo-gui and its queue heatmap
//! (`macacc simulate --env atsc --policy RUN [--gui] [--plot]`), against the
//! real SUMO on a tiny trained run (one 24-step episode). The GUI runs on
//! an Xvfb display the test starts itself. Without SUMO, sumo-gui or
//! Xvfb the tests skip with a message, except under CI=true, where they
//! fail (scripts/components/20-sumo.sh and 25-xvfb.sh install them).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;

use macacc::algo::Algorithm;
use macacc::config::{Config, Environment};
use macacc::env::atsc::simulate::QueueMatrix;
use macacc::report::figures;
use macacc::simulate::{queue_figure, queue_title};
use macacc::train::{RunOptions, train_run};

const SEED: u64 = 7;
const STEPS: usize = 24;

fn on_path(bin: &str) -> bool {
    std::env::var_os("PATH")
        .map(|p| std::env::split_paths(&p).any(|d| d.join(bin).is_file()))
        .unwrap_or(false)
}

fn ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v == "true")
}

/// Whether every one of `bins` is installed; under CI=true a missing one
/// is a failure.
fn present(test: &str, bins: &[&str], installer: &str) -> bool {
    let missing: Vec<&str> = bins.iter().copied().filter(|b| !on_path(b)).collect();
    if missing.is_empty() {
        return true;
    }
    if ci() {
        panic!("{test}: {missing:?} missing under CI=true ({installer} installs them)");
    }
    eprintln!("{test}: SKIPPED, {missing:?} not installed ({installer})");
    false
}

fn sumo_present(test: &str) -> bool {
    present(
        test,
        &["sumo", "netconvert"],
        "scripts/components/20-sumo.sh",
    )
}

/// Xvfb's binary: `MACACC_XVFB` (25-xvfb.sh exports it) or `Xvfb` on PATH.
fn xvfb_binary() -> String {
    std::env::var("MACACC_XVFB").unwrap_or_else(|_| "Xvfb".to_string())
}

fn gui_present(test: &str) -> bool {
    let xvfb = xvfb_binary();
    let xvfb_ok = if xvfb.contains('/') {
        Path::new(&xvfb).is_file()
    } else {
        on_path(&xvfb)
    };
    if !xvfb_ok {
        if ci() {
            panic!(
                "{test}: {xvfb} missing under CI=true (scripts/components/25-xvfb.sh installs it)"
            );
        }
        eprintln!("{test}: SKIPPED, {xvfb} not installed (apt-get install xvfb)");
        return false;
    }
    sumo_present(test) && present(test, &["sumo-gui"], "scripts/components/25-xvfb.sh")
}

/// An Xvfb server on a display it picks itself, killed on drop.
struct Xvfb {
    child: Child,
    display: String,
}

impl Xvfb {
    fn start() -> Self {
        // -displayfd 1: Xvfb chooses a free display and writes its number
        // to our pipe once it accepts connections.
        let mut child = Command::new(xvfb_binary())
            .args(["-displayfd", "1", "-screen", "0", "1600x1200x24"])
            .args(["-nolisten", "tcp"])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("cannot start Xvfb");
        let mut line = String::new();
        let out = child.stdout.take().expect("Xvfb's stdout");
        BufReader::new(out)
            .read_line(&mut line)
            .expect("cannot read Xvfb's display number");
        let n = line.trim();
        assert!(
            !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()),
            "Xvfb gave no display number (it exited: {:?})",
            child.try_wait()
        );
        Self {
            display: format!(":{n}"),
            child,
        }
    }
}

impl Drop for Xvfb {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_TARGET_TMPDIR")).join("atsc-gui")
}

/// A tiny trained run (IA2C, one episode of 24 steps), made once per test
/// binary; its network cache is its parent directory.
fn tiny_run() -> PathBuf {
    static RUN: OnceLock<PathBuf> = OnceLock::new();
    RUN.get_or_init(|| {
        let dir = root().join("run");
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(root()).unwrap();
        let mut cfg = Config {
            environment: Environment::Atsc,
            ..Config::default()
        };
        let mut a = cfg.atsc_config();
        a.episode_steps = STEPS;
        a.n_step = 12;
        cfg.atsc = Some(a);
        cfg.train.algorithm = Algorithm::Ia2c;
        cfg.train.steps = STEPS as u64;
        cfg.train.checkpoint_every = STEPS as u64;
        cfg.train.n_fc = 16;
        cfg.train.n_lstm = 16;
        cfg.validate().unwrap();
        let opts = RunOptions {
            dir: dir.clone(),
            resume: false,
            steps: None,
        };
        train_run(Some(cfg), &opts, &mut ()).unwrap();
        dir
    })
    .clone()
}

/// `macacc simulate --env atsc --policy RUN --seed 7 --output OUT` plus
/// `extra`; `display` is DISPLAY (None: unset). Panics on failure.
fn simulate(out: &Path, extra: &[&str], display: Option<&str>) {
    let mut c = Command::new(env!("CARGO_BIN_EXE_macacc"));
    c.args(["simulate", "--env", "atsc", "--seed", &SEED.to_string()])
        .arg("--policy")
        .arg(tiny_run())
        .arg("--output")
        .arg(out)
        .args(extra);
    match display {
        // sumo-gui keeps its settings under $HOME (.foxrc): a home of the
        // test's own keeps the user's out of the replay and the test's out
        // of the user's home.
        Some(d) => c
            .env("DISPLAY", d)
            .env("HOME", root().join("home"))
            .env_remove("XDG_CONFIG_HOME"),
        None => c.env_remove("DISPLAY"),
    };
    let o = c.output().expect("cannot run macacc");
    assert!(
        o.status.success(),
        "simulate {extra:?} failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// An image as rows of RGB pixels.
struct Image {
    width: usize,
    height: usize,
    rgb: Vec<[u8; 3]>,
}

fn decode(path: &Path) -> Image {
    let f = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut d = png::Decoder::new(std::io::BufReader::new(f));
    d.set_transformations(png::Transformations::normalize_to_color8());
    let mut r = d.read_info().expect("a PNG header");
    let mut buf = vec![0; r.output_buffer_size().expect("a PNG size")];
    let info = r.next_frame(&mut buf).expect("PNG image data");
    let step = match info.color_type {
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Indexed => panic!("indexed colours left after normalising"),
    };
    let rgb = buf[..info.buffer_size()]
        .chunks_exact(step)
        .map(|p| {
            if step >= 3 {
                [p[0], p[1], p[2]]
            } else {
                [p[0]; 3]
            }
        })
        .collect();
    Image {
        width: info.width as usize,
        height: info.height as usize,
        rgb,
    }
}

/// The commonest colour.
fn background(img: &Image) -> [u8; 3] {
    let mut counts = std::collections::HashMap::<[u8; 3], usize>::new();
    for p in &img.rgb {
        *counts.entry(*p).or_default() += 1;
    }
    counts
        .into_iter()
        .max_by_key(|&(c, n)| (n, c))
        .map(|(c, _)| c)
        .unwrap_or([0; 3])
}

/// Whether a screenshot shows the grid rather than an empty view: at least
/// 4 distinct colours (background, roads and junctions, detectors, lane
/// markings; sumo-gui draws without anti-aliasing here), at least
/// 2% of the pixels off the background (the commonest colour; the grid's
/// roads cover several per cent), spread over at least 5 of the 9 cells
/// of a 3x3 division (0.5% of a cell at least), so a corner legend alone
/// does not pass. Err says which part failed.
fn shows_network(img: &Image) -> Result<String, String> {
    use std::collections::HashMap;
    let mut counts: HashMap<[u8; 3], usize> = HashMap::new();
    for p in &img.rgb {
        *counts.entry(*p).or_default() += 1;
    }
    let bg = background(img);
    if counts.len() < 4 {
        return Err(format!("{} distinct colours, fewer than 4", counts.len()));
    }
    let total = img.rgb.len();
    let off = img.rgb.iter().filter(|p| **p != bg).count();
    if (off as f64) < 0.02 * total as f64 {
        return Err(format!(
            "{off} of {total} pixels off the background, under 2%"
        ));
    }
    let mut cells = [0usize; 9];
    for (k, p) in img.rgb.iter().enumerate() {
        if *p != bg {
            let (x, y) = (k % img.width, k / img.width);
            cells[3 * (3 * y / img.height) + 3 * x / img.width] += 1;
        }
    }
    let cell = (img.width / 3) * (img.height / 3);
    let drawn = cells
        .iter()
        .filter(|&&n| n as f64 >= 0.005 * cell as f64)
        .count();
    if drawn < 5 {
        return Err(format!("drawn in {drawn} of 9 cells, fewer than 5"));
    }
    Ok(format!(
        "{} colours, {off} of {total} pixels off the background, drawn in {drawn} of 9 cells",
        counts.len()
    ))
}

#[test]
fn the_gui_replay_equals_the_headless_run_and_its_screenshot_shows_the_grid() {
    let test = "the_gui_replay_equals_the_headless_run_and_its_screenshot_shows_the_grid";
    if !gui_present(test) {
        return;
    }
    let dir = root().join("gui");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let (headless, replayed, shot) = (
        dir.join("headless.csv"),
        dir.join("gui.csv"),
        dir.join("shot.png"),
    );
    simulate(&headless, &[], None);
    std::fs::create_dir_all(root().join("home")).unwrap();
    let x = Xvfb::start();
    let shot_arg = shot.to_str().unwrap();
    simulate(
        &replayed,
        &["--gui", "--gui-delay", "0", "--screenshot", shot_arg],
        Some(&x.display),
    );
    let a = std::fs::read_to_string(&headless).unwrap();
    let b = std::fs::read_to_string(&replayed).unwrap();
    // Header, the reset row, one row per step.
    assert_eq!(a.lines().count(), STEPS + 2);
    assert!(
        a == b,
        "the GUI replay's CSV differs from the headless run's"
    );
    let img = decode(&shot);
    // sumo-gui's window is 1280x960; its view, inside the menus and the
    // status bar, is somewhat smaller.
    assert!(
        (600..=1280).contains(&img.width) && (400..=960).contains(&img.height),
        "screenshot of {}x{}",
        img.width,
        img.height
    );
    match shows_network(&img) {
        Ok(stats) => eprintln!("the screenshot shows the grid: {stats}"),
        Err(e) => panic!(
            "the screenshot {} does not show the grid: {e}",
            shot.display()
        ),
    }
    // The same check refuses an empty view: the background alone, and the
    // screenshot with everything but its bottom-left corner (where
    // sumo-gui draws the scale bar) painted over with the background.
    let bg = background(&img);
    let blank = Image {
        rgb: vec![bg; img.rgb.len()],
        ..img
    };
    assert!(shows_network(&blank).is_err());
    let mut legend = decode(&shot);
    let (w, h) = (legend.width, legend.height);
    for (k, p) in legend.rgb.iter_mut().enumerate() {
        let (x, y) = (k % w, k / w);
        if !(x < 200 && y + 60 > h) {
            *p = bg;
        }
    }
    let e = shows_network(&legend).expect_err("a legend alone passed");
    eprintln!("the legend alone fails: {e}");
}

#[test]
fn without_a_display_the_gui_says_how_to_get_one() {
    let test = "without_a_display_the_gui_says_how_to_get_one";
    if !sumo_present(test) {
        return;
    }
    let out = root().join("no-display.csv");
    let o = Command::new(env!("CARGO_BIN_EXE_macacc"))
        .args(["simulate", "--env", "atsc", "--seed", "1", "--gui"])
        .arg("--policy")
        .arg(tiny_run())
        .arg("--output")
        .arg(&out)
        .env_remove("DISPLAY")
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("DISPLAY") && e.contains("xvfb-run -a"), "{e}");
    assert!(!out.exists());
}

/// The simulate CSV's rewards, parsed here: `r[t - 1][i]` is column
/// `r_{i+1}` of the row of step t (1..=T), located by the header.
fn csv_rewards(text: &str) -> Vec<[f64; 25]> {
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().expect("a header").split(',').collect();
    let col: Vec<usize> = (1..=25)
        .map(|i| {
            let name = format!("r_{i}");
            header
                .iter()
                .position(|h| *h == name)
                .unwrap_or_else(|| panic!("no column {name}"))
        })
        .collect();
    lines
        .skip(1) // the reset row: no step's rewards
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            let mut r = [0.0; 25];
            for (i, &c) in col.iter().enumerate() {
                r[i] = f[c].parse().expect("a number");
            }
            r
        })
        .collect()
}

#[test]
fn the_queue_heatmap_draws_the_csv_numbers() {
    let test = "the_queue_heatmap_draws_the_csv_numbers";
    if !sumo_present(test) {
        return;
    }
    let dir = root().join("plot");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let (csv, png_path, svg_path) = (
        dir.join("run.csv"),
        dir.join("queue.png"),
        dir.join("queue.svg"),
    );
    simulate(&csv, &["--plot", png_path.to_str().unwrap()], None);
    let rewards = csv_rewards(&std::fs::read_to_string(&csv).unwrap());
    assert_eq!(rewards.len(), STEPS);
    // The matrix by hand from the CSV: intersection i's queue at the end
    // of step t is minus its reward, at t * 5 s.
    let time_s: Vec<f64> = (1..=STEPS).map(|t| 5.0 * t as f64).collect();
    let queue: Vec<Vec<f64>> = (0..25)
        .map(|i| {
            rewards
                .iter()
                .map(|r| if r[i] == 0.0 { 0.0 } else { -r[i] })
                .collect()
        })
        .collect();
    assert!(
        queue.iter().flatten().any(|&q| q > 0.0),
        "no queue at all: the comparison would say little"
    );
    let m = QueueMatrix {
        time_s,
        queue: queue.clone(),
    };
    assert_eq!(
        QueueMatrix::from_rewards(&rewards, 5.0),
        m,
        "the library's matrix is not minus the CSV's rewards"
    );
    // The figure drawn from these numbers is byte for byte the one the
    // command wrote (drawing is deterministic, the font embedded).
    let fig = queue_figure(&m, &queue_title(SEED, &Algorithm::Ia2c.to_string()));
    let want = figures::png(&fig).unwrap();
    let got = std::fs::read(&png_path).unwrap();
    assert!(
        got == want,
        "the heatmap {} is not the CSV's numbers drawn",
        png_path.display()
    );
    let figures::Kind::Heatmap { rows, values, .. } = &fig.kind else {
        panic!("not a heatmap")
    };
    assert_eq!((rows[0].as_str(), rows[24].as_str()), ("nt1", "nt25"));
    assert_eq!(values, &queue);
    // 900 wide; 22 px per intersection plus 140, at least 540: 690.
    let img = decode(&png_path);
    assert_eq!((img.width, img.height), (900, 690));
    // SVG by the extension, the same figure.
    simulate(&csv, &["--plot", svg_path.to_str().unwrap()], None);
    let svg = std::fs::read_to_string(&svg_path).unwrap();
    assert_eq!(svg, figures::svg(&fig).unwrap());
}

#[test]
fn a_grid_run_asked_for_as_a_platoon_names_the_flag() {
    let test = "a_grid_run_asked_for_as_a_platoon_names_the_flag";
    if !sumo_present(test) {
        return;
    }
    let out = root().join("as-platoon.csv");
    let o = Command::new(env!("CARGO_BIN_EXE_macacc"))
        .args(["simulate", "--init-factor", "1", "--policy"])
        .arg(tiny_run())
        .arg("--output")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("environment \"atsc\", not \"cacc\"") && e.contains("--env atsc"),
        "{e}"
    );
    assert!(!out.exists());
}
