//! The 5x5 signalised grid of docs/model.md section 9: the SUMO input files
//! (nodes, edge types, edges, connections, signal programs, detectors,
//! routes, the simulation configuration), built with plain
//! `netconvert -c` and cached per settings.
//!
//! Layout: intersection `nt(5r+c+1)` at (200c, 200r), r = 0 in the south;
//! boundary nodes 75 m outside: `np1..np5` south (west to east),
//! `np6..np10` east (south to north), `np11..np15` north (east to west),
//! `np16..np20` west (north to south). The files are written byte for byte
//! as the reference's builder writes them (same element order and number
//! formats), so netconvert builds the same network; the only change is the
//! detectors' output file (`NUL`: nothing is written).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use super::AtscError;

/// Grid size (intersections per side).
pub const N: usize = 5;
/// Block length [m].
const BLOCK: usize = 200;
/// Distance of the boundary nodes outside the grid [m].
const OUTER: usize = 75;

/// Settings the written files depend on.
#[derive(Debug, Clone, PartialEq)]
pub struct NetworkSettings {
    /// Peak of flow group 1 (north->south, west->east) [veh/h].
    pub peak_flow1: f64,
    /// Peak of flow group 2 (the counter-flows) [veh/h].
    pub peak_flow2: f64,
    /// End of the simulation in the SUMO configuration [s].
    pub end_s: u64,
}

/// Intersection id of row r (0 = south), column c (0 = west).
pub fn nt(r: usize, c: usize) -> String {
    format!("nt{}", N * r + c + 1)
}

/// The neighbouring node of intersection (r, c) towards north, east,
/// south, west: another intersection or the boundary node on that side.
fn north(r: usize, c: usize) -> String {
    if r + 1 < N {
        nt(r + 1, c)
    } else {
        format!("np{}", 3 * N - c)
    }
}
fn south(r: usize, c: usize) -> String {
    if r > 0 {
        nt(r - 1, c)
    } else {
        format!("np{}", c + 1)
    }
}
fn east(r: usize, c: usize) -> String {
    if c + 1 < N {
        nt(r, c + 1)
    } else {
        format!("np{}", N + 1 + r)
    }
}
fn west(r: usize, c: usize) -> String {
    if c > 0 {
        nt(r, c - 1)
    } else {
        format!("np{}", 4 * N - r)
    }
}

/// (row, column) of the boundary intersection attached to `np{k}`, k in 1..=20.
fn boundary_anchor(k: usize) -> (usize, usize) {
    match k {
        1..=5 => (0, k - 1),
        6..=10 => (k - 6, N - 1),
        11..=15 => (N - 1, 15 - k),
        _ => (20 - k, 0),
    }
}

fn nodes_xml() -> String {
    let mut s = String::from("<nodes>\n");
    let node = |s: &mut String, id: &str, x: f64, y: f64, ty: &str| {
        let _ = writeln!(
            s,
            "  <node id=\"{id}\" x=\"{x:.2}\" y=\"{y:.2}\" type=\"{ty}\"/>"
        );
    };
    for r in 0..N {
        for c in 0..N {
            node(
                &mut s,
                &nt(r, c),
                (BLOCK * c) as f64,
                (BLOCK * r) as f64,
                "traffic_light",
            );
        }
    }
    let far = (BLOCK * (N - 1) + OUTER) as f64;
    let o = -(OUTER as f64);
    for k in 1..=4 * N {
        let (r, c) = boundary_anchor(k);
        let (x, y) = match k {
            1..=5 => ((BLOCK * c) as f64, o),
            6..=10 => (far, (BLOCK * r) as f64),
            11..=15 => ((BLOCK * c) as f64, far),
            _ => (o, (BLOCK * r) as f64),
        };
        node(&mut s, &format!("np{k}"), x, y, "priority");
    }
    s.push_str("</nodes>\n");
    s
}

fn types_xml() -> String {
    "<types>\n  <type id=\"a\" priority=\"2\" numLanes=\"2\" speed=\"20.00\"/>\n  \
     <type id=\"b\" priority=\"1\" numLanes=\"1\" speed=\"11.00\"/>\n</types>\n"
        .to_string()
}

/// Boundary links in the reference's order: (intersection number, boundary
/// number) of the east/west roads (type a), then the south/north avenues (b).
const EW_LINKS: [(usize, usize); 10] = [
    (5, 6),
    (10, 7),
    (15, 8),
    (20, 9),
    (25, 10),
    (21, 16),
    (16, 17),
    (11, 18),
    (6, 19),
    (1, 20),
];
const NS_LINKS: [(usize, usize); 10] = [
    (1, 1),
    (2, 2),
    (3, 3),
    (4, 4),
    (5, 5),
    (25, 11),
    (24, 12),
    (23, 13),
    (22, 14),
    (21, 15),
];

fn edges_xml() -> String {
    let mut s = String::from("<edges>\n");
    let edge = |s: &mut String, a: &str, b: &str, ty: &str| {
        let _ = writeln!(
            s,
            "  <edge id=\"{a}_{b}\" from=\"{a}\" to=\"{b}\" type=\"{ty}\"/>"
        );
    };
    for (links, ty) in [(&EW_LINKS, "a"), (&NS_LINKS, "b")] {
        for &(i, j) in links {
            let (a, b) = (format!("nt{i}"), format!("np{j}"));
            edge(&mut s, &a, &b, ty);
            edge(&mut s, &b, &a, ty);
        }
    }
    for r in 0..N {
        for c in 0..N - 1 {
            edge(&mut s, &nt(r, c), &nt(r, c + 1), "a");
            edge(&mut s, &nt(r, c + 1), &nt(r, c), "a");
        }
    }
    for c in 0..N {
        for r in 0..N - 1 {
            edge(&mut s, &nt(r, c), &nt(r + 1, c), "b");
            edge(&mut s, &nt(r + 1, c), &nt(r, c), "b");
        }
    }
    s.push_str("</edges>\n");
    s
}

/// Intersections in the order the reference lists their connections:
/// the east/west boundary ones, the remaining south/north boundary ones,
/// then the inner ones.
const CONNECTION_ORDER: [usize; 25] = [
    5, 10, 15, 20, 25, 21, 16, 11, 6, 1, 2, 3, 4, 24, 23, 22, 7, 8, 9, 12, 13, 14, 17, 18, 19,
];

fn connections_xml() -> String {
    let mut s = String::from("<connections>\n");
    for &k in &CONNECTION_ORDER {
        let (r, c) = ((k - 1) / N, (k - 1) % N);
        let cur = nt(r, c);
        let (n, e, so, w) = (north(r, c), east(r, c), south(r, c), west(r, c));
        // (from, to, fromLane, toLane): through, left, right.
        let cons = [
            (&so, &n, 0, 0),
            (&n, &so, 0, 0),
            (&w, &e, 0, 0),
            (&e, &w, 0, 0),
            (&so, &w, 0, 1),
            (&n, &e, 0, 1),
            (&w, &n, 1, 0),
            (&e, &so, 1, 0),
            (&so, &e, 0, 0),
            (&n, &w, 0, 0),
            (&w, &so, 0, 0),
            (&e, &n, 0, 0),
        ];
        for (from, to, fl, tl) in cons {
            let _ = writeln!(
                s,
                "  <connection from=\"{from}_{cur}\" to=\"{cur}_{to}\" fromLane=\"{fl}\" toLane=\"{tl}\"/>"
            );
        }
    }
    s.push_str("</connections>\n");
    s
}

fn tls_xml() -> String {
    // The static program only runs until TraCI sets the first state.
    const PHASES: [&str; 6] = [
        "GGgrrrGGgrrr",
        "yyyrrryyyrrr",
        "rrrGrGrrrGrG",
        "rrrGryrrrGry",
        "rrrGGrrrrGGr",
        "rrryyrrrryyr",
    ];
    let mut s = String::from("<additional>\n");
    for k in 1..=N * N {
        let _ = writeln!(
            s,
            "  <tlLogic id=\"nt{k}\" programID=\"0\" offset=\"0\" type=\"static\">"
        );
        for (p, state) in PHASES.iter().enumerate() {
            let d = if p % 2 == 0 { 30 } else { 3 };
            let _ = writeln!(s, "    <phase duration=\"{d}\" state=\"{state}\"/>");
        }
        s.push_str("  </tlLogic>\n");
    }
    s.push_str("</additional>\n");
    s
}

fn netccfg_xml() -> String {
    "<configuration>\n  <input>\n    <edge-files value=\"exp.edg.xml\"/>\n    \
     <node-files value=\"exp.nod.xml\"/>\n    <type-files value=\"exp.typ.xml\"/>\n    \
     <tllogic-files value=\"exp.tll.xml\"/>\n    <connection-files value=\"exp.con.xml\"/>\n  \
     </input>\n  <output>\n    <output-file value=\"exp.net.xml\"/>\n  </output>\n</configuration>\n"
        .to_string()
}

/// The lane-area detectors: one per incoming lane of every intersection,
/// id = lane id, 50 m to 1 m before the stop line, output discarded.
fn detectors_xml() -> String {
    let mut s = String::from("<additional>\n");
    let det = |s: &mut String, from: &str, to: &str, lane: usize| {
        let _ = writeln!(
            s,
            "  <laneAreaDetector file=\"NUL\" freq=\"1\" id=\"{from}_{to}_{lane}\" \
             lane=\"{from}_{to}_{lane}\" pos=\"-50\" endPos=\"-1\"/>"
        );
    };
    for (k, &(i, j)) in EW_LINKS.iter().chain(&NS_LINKS).enumerate() {
        let (a, b) = (format!("np{j}"), format!("nt{i}"));
        det(&mut s, &a, &b, 0);
        if k < EW_LINKS.len() {
            det(&mut s, &a, &b, 1);
        }
    }
    for r in 0..N {
        for c in 0..N - 1 {
            let (a, b) = (nt(r, c), nt(r, c + 1));
            det(&mut s, &a, &b, 0);
            det(&mut s, &b, &a, 0);
            det(&mut s, &a, &b, 1);
            det(&mut s, &b, &a, 1);
        }
    }
    for c in 0..N {
        for r in 0..N - 1 {
            let (a, b) = (nt(r, c), nt(r + 1, c));
            det(&mut s, &a, &b, 0);
            det(&mut s, &b, &a, 0);
        }
    }
    s.push_str("</additional>\n");
    s
}

/// Edge between boundary node `np{k}` and its intersection, inbound
/// (`np_nt`) or outbound (`nt_np`).
fn boundary_edge(k: usize, inbound: bool) -> String {
    let (r, c) = boundary_anchor(k);
    if inbound {
        format!("np{k}_{}", nt(r, c))
    } else {
        format!("{}_np{k}", nt(r, c))
    }
}

/// A flow group: origin boundary nodes, destination boundary nodes, peak
/// flow [veh/h], ratio per 5-minute bin.
type FlowGroup<'a> = ([usize; 3], [usize; 3], f64, &'a [f64; 7]);

/// The demand: four flow groups in 5-minute bins (docs/model.md section 9), flow ids
/// `f{bin}_{k}`, `vehsPerHour` truncated to an integer as the reference
/// prints it.
fn routes_xml(peak1: f64, peak2: f64) -> String {
    const RATIOS1: [f64; 7] = [0.4, 0.7, 0.9, 1.0, 0.75, 0.5, 0.25];
    const RATIOS2: [f64; 7] = [0.3, 0.8, 0.9, 1.0, 0.8, 0.6, 0.2];
    // (origins, destinations, peak, ratios) of the four groups.
    let groups: [FlowGroup; 4] = [
        ([12, 13, 14], [2, 3, 4], peak1 * 0.6, &RATIOS1),
        ([16, 18, 20], [6, 8, 10], peak1, &RATIOS1),
        ([2, 3, 4], [14, 13, 12], peak2 * 0.6, &RATIOS2),
        ([6, 8, 10], [20, 18, 16], peak2, &RATIOS2),
    ];
    let mut s =
        String::from("<routes>\n  <vType id=\"type1\" length=\"5\" accel=\"5\" decel=\"10\"/>\n");
    const BINS: usize = 10;
    const BIN_S: usize = 300;
    let late = BINS - RATIOS1.len(); // first bin of group 2
    for bin in 0..BINS {
        let mut k = 0;
        let mut active: Vec<(usize, usize)> = Vec::with_capacity(4);
        if bin < RATIOS1.len() {
            active.extend([(0, bin), (1, bin)]);
        }
        if bin >= late {
            active.extend([(2, bin - late), (3, bin - late)]);
        }
        for (g, idx) in active {
            let (orig, dest, peak, ratios) = &groups[g];
            let flow = peak * ratios[idx];
            for (o, d) in orig.iter().zip(dest) {
                let _ = writeln!(
                    s,
                    "  <flow id=\"f{bin}_{k}\" departPos=\"random_free\" from=\"{}\" to=\"{}\" \
                     begin=\"{}\" end=\"{}\" vehsPerHour=\"{}\" type=\"type1\"/>",
                    boundary_edge(*o, true),
                    boundary_edge(*d, false),
                    bin * BIN_S,
                    (bin + 1) * BIN_S,
                    flow.trunc() as i64
                );
                k += 1;
            }
        }
    }
    s.push_str("</routes>\n");
    s
}

fn sumocfg_xml(end_s: u64) -> String {
    format!(
        "<configuration>\n  <input>\n    <net-file value=\"exp.net.xml\"/>\n    \
         <route-files value=\"exp.rou.xml\"/>\n    <additional-files value=\"exp.add.xml\"/>\n  \
         </input>\n  <time>\n    <begin value=\"0\"/>\n    <end value=\"{end_s}\"/>\n  \
         </time>\n</configuration>\n"
    )
}

/// The input files (name, content) for the given settings.
pub fn input_files(s: &NetworkSettings) -> Vec<(&'static str, String)> {
    vec![
        ("exp.nod.xml", nodes_xml()),
        ("exp.typ.xml", types_xml()),
        ("exp.edg.xml", edges_xml()),
        ("exp.con.xml", connections_xml()),
        ("exp.tll.xml", tls_xml()),
        ("exp.netccfg", netccfg_xml()),
        ("exp.add.xml", detectors_xml()),
        ("exp.rou.xml", routes_xml(s.peak_flow1, s.peak_flow2)),
        ("exp.sumocfg", sumocfg_xml(s.end_s)),
    ]
}

/// 64-bit FNV-1a: a stable content hash for the cache directory name.
fn fnv1a(h: &mut u64, bytes: &[u8]) {
    for &b in bytes {
        *h ^= u64::from(b);
        *h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
}

/// How to run a SUMO tool, with the install hint when it is missing.
pub fn tool_command(binary: &str) -> Result<Command, AtscError> {
    let found = if binary.contains('/') {
        Path::new(binary).is_file()
    } else {
        std::env::var_os("PATH")
            .map(|p| std::env::split_paths(&p).any(|d| d.join(binary).is_file()))
            .unwrap_or(false)
    };
    if !found {
        return Err(AtscError::Missing(binary.to_string()));
    }
    Ok(Command::new(binary))
}

/// The first line of `netconvert --version` (part of the cache key).
fn netconvert_version(binary: &str) -> Result<String, AtscError> {
    static CACHE: OnceLock<std::sync::Mutex<Vec<(String, String)>>> = OnceLock::new();
    let cache = CACHE.get_or_init(Default::default);
    if let Ok(c) = cache.lock()
        && let Some((_, v)) = c.iter().find(|(b, _)| b == binary)
    {
        return Ok(v.clone());
    }
    let out = tool_command(binary)?
        .arg("--version")
        .output()
        .map_err(|e| AtscError::Tool(format!("cannot run `{binary} --version`: {e}")))?;
    let text = String::from_utf8_lossy(&out.stdout);
    let v = text.lines().next().unwrap_or("").trim().to_string();
    if !out.status.success() || v.is_empty() {
        return Err(AtscError::Tool(format!(
            "`{binary} --version` failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        )));
    }
    if let Ok(mut c) = cache.lock() {
        c.push((binary.to_string(), v.clone()));
    }
    Ok(v)
}

/// A built network directory: `exp.sumocfg` and everything it names.
#[derive(Debug, Clone)]
pub struct BuiltNetwork {
    pub dir: PathBuf,
    /// Whether this call built it (false: found in the cache).
    pub built: bool,
}

/// The file in a cached network directory holding the FNV-1a hash of
/// every other file in it, written last when the network is built.
const STAMP: &str = "macacc-cache.stamp";

/// The hash of the files of `dir` but the stamp (names and contents, sorted).
fn content_hash(dir: &Path) -> std::io::Result<u64> {
    let mut names: Vec<String> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok())
        .filter(|e| e.file_type().is_ok_and(|t| t.is_file()))
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n != STAMP)
        .collect();
    names.sort();
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for n in names {
        fnv1a(&mut h, n.as_bytes());
        fnv1a(&mut h, &[0]);
        fnv1a(&mut h, &std::fs::read(dir.join(&n))?);
        fnv1a(&mut h, &[0]);
    }
    Ok(h)
}

fn write_stamp(dir: &Path) -> std::io::Result<()> {
    let h = content_hash(dir)?;
    std::fs::write(dir.join(STAMP), format!("{h:016x}\n"))
}

/// Whether the cached network in `dir` is what was built: its stamp
/// matches its files. A directory built before stamps is given one.
fn cache_intact(dir: &Path) -> bool {
    let Ok(h) = content_hash(dir) else {
        return false;
    };
    match std::fs::read_to_string(dir.join(STAMP)) {
        Ok(s) => s.trim() == format!("{h:016x}"),
        // Built by an earlier macacc: trust the complete network file
        // (netconvert writes it last) and stamp it from now on.
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            let ok = std::fs::read_to_string(dir.join("exp.net.xml"))
                .is_ok_and(|t| t.trim_end().ends_with("</net>"));
            ok && write_stamp(dir).is_ok()
        }
        Err(_) => false,
    }
}

impl BuiltNetwork {
    pub fn sumocfg(&self) -> PathBuf {
        self.dir.join("exp.sumocfg")
    }
}

/// Write the inputs and run `netconvert -c exp.netccfg` in
/// `cache_dir/net-<hash>` unless that directory exists already. The hash
/// covers every written file and netconvert's version, so changed settings
/// or another SUMO give another directory. Built in a temporary directory
/// and renamed into place, so a crash never leaves a half-built network.
pub fn build(
    cache_dir: &Path,
    settings: &NetworkSettings,
    netconvert: &str,
) -> Result<BuiltNetwork, AtscError> {
    let version = netconvert_version(netconvert)?;
    let files = input_files(settings);
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    fnv1a(&mut h, version.as_bytes());
    for (name, text) in &files {
        fnv1a(&mut h, name.as_bytes());
        fnv1a(&mut h, &[0]);
        fnv1a(&mut h, text.as_bytes());
        fnv1a(&mut h, &[0]);
    }
    let dir = cache_dir.join(format!("net-{h:016x}"));
    if dir.join("exp.net.xml").is_file() {
        if cache_intact(&dir) {
            return Ok(BuiltNetwork { dir, built: false });
        }
        // A truncated or edited cache entry (a full disk, a hand edit):
        // SUMO would fail on it every time, so build it again.
        tracing::warn!(
            "the cached network {} is corrupted; rebuilding it",
            dir.display()
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
    let io = |what: &str, p: &Path, e: std::io::Error| {
        AtscError::Tool(format!("cannot {what} {}: {e}", p.display()))
    };
    std::fs::create_dir_all(cache_dir).map_err(|e| io("create", cache_dir, e))?;
    // Unique per call too: two builds in one process (threads) must not
    // share a temporary directory.
    static BUILDS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let k = BUILDS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = cache_dir.join(format!(".tmp-net-{h:016x}-{}-{k}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir(&tmp).map_err(|e| io("create", &tmp, e))?;
    let result = (|| {
        for (name, text) in &files {
            let p = tmp.join(name);
            std::fs::write(&p, text).map_err(|e| io("write", &p, e))?;
        }
        let out = tool_command(netconvert)?
            .arg("-c")
            .arg("exp.netccfg")
            .current_dir(&tmp)
            .output()
            .map_err(|e| AtscError::Tool(format!("cannot run {netconvert}: {e}")))?;
        let stamped =
            out.status.success() && tmp.join("exp.net.xml").is_file() && write_stamp(&tmp).is_ok();
        if !stamped {
            return Err(AtscError::Tool(format!(
                "`{netconvert} -c exp.netccfg` in {} failed ({}): {}{}",
                tmp.display(),
                out.status,
                String::from_utf8_lossy(&out.stdout).trim(),
                String::from_utf8_lossy(&out.stderr).trim()
            )));
        }
        match std::fs::rename(&tmp, &dir) {
            Ok(()) => Ok(()),
            // Another process built the same network meanwhile: use theirs.
            Err(_) if dir.join("exp.net.xml").is_file() => {
                let _ = std::fs::remove_dir_all(&tmp);
                Ok(())
            }
            Err(e) => Err(io("move the built network to", &dir, e)),
        }
    })();
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result.map(|()| BuiltNetwork { dir, built: true })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn default_files() -> Vec<(&'static str, String)> {
        input_files(&NetworkSettings {
            peak_flow1: 1100.0,
            peak_flow2: 925.0,
            end_s: 3600,
        })
    }

    fn file(name: &str) -> String {
        default_files()
            .into_iter()
            .find(|(n, _)| *n == name)
            .unwrap()
            .1
    }

    #[test]
    fn counts_of_nodes_edges_connections_detectors_flows() {
        assert_eq!(file("exp.nod.xml").matches("<node ").count(), 45);
        assert_eq!(file("exp.edg.xml").matches("<edge ").count(), 120);
        assert_eq!(file("exp.con.xml").matches("<connection ").count(), 300);
        assert_eq!(
            file("exp.add.xml").matches("<laneAreaDetector ").count(),
            150
        );
        assert_eq!(file("exp.rou.xml").matches("<flow ").count(), 84);
        assert_eq!(file("exp.tll.xml").matches("<tlLogic ").count(), 25);
    }

    #[test]
    fn boundary_nodes_sit_where_spec_9_says() {
        let n = file("exp.nod.xml");
        // np1 south of nt1, np6 east of nt5, np11 north of nt25, np16 west of nt21.
        assert!(n.contains("<node id=\"np1\" x=\"0.00\" y=\"-75.00\" type=\"priority\"/>"));
        assert!(n.contains("<node id=\"np6\" x=\"875.00\" y=\"0.00\" type=\"priority\"/>"));
        assert!(n.contains("<node id=\"np11\" x=\"800.00\" y=\"875.00\" type=\"priority\"/>"));
        assert!(n.contains("<node id=\"np16\" x=\"-75.00\" y=\"800.00\" type=\"priority\"/>"));
        assert!(n.contains("<node id=\"nt7\" x=\"200.00\" y=\"200.00\" type=\"traffic_light\"/>"));
    }

    #[test]
    fn first_flows_are_the_hand_computed_ones() {
        let r = file("exp.rou.xml");
        // Bin 0, group 1: 1100 * 0.6 * 0.4 = 264 veh/h from np12 (north of nt24).
        assert!(r.contains(
            "<flow id=\"f0_0\" departPos=\"random_free\" from=\"np12_nt24\" to=\"nt2_np2\" begin=\"0\" end=\"300\" vehsPerHour=\"264\" type=\"type1\"/>"
        ));
        // Bin 3: group 1 at its peak (660, 1100) then group 2 at 0.3:
        // 925 * 0.6 * 0.3 = 166.5 -> 166, 925 * 0.3 = 277.5 -> 277.
        assert!(r.contains("id=\"f3_6\" departPos=\"random_free\" from=\"np2_nt2\" to=\"nt22_np14\" begin=\"900\" end=\"1200\" vehsPerHour=\"166\""));
        assert!(r.contains("id=\"f3_9\" departPos=\"random_free\" from=\"np6_nt5\" to=\"nt1_np20\" begin=\"900\" end=\"1200\" vehsPerHour=\"277\""));
        // Nothing departs after 3000 s.
        assert!(r.contains("begin=\"2700\" end=\"3000\""));
        assert!(!r.contains("begin=\"3000\""));
    }

    #[test]
    fn connections_of_an_inner_node() {
        let c = file("exp.con.xml");
        // nt13 (r 2, c 2): left from the south avenue into the west street's lane 1.
        assert!(c.contains(
            "<connection from=\"nt8_nt13\" to=\"nt13_nt12\" fromLane=\"0\" toLane=\"1\"/>"
        ));
        // Left from the west street's lane 1 onto the north avenue.
        assert!(c.contains(
            "<connection from=\"nt12_nt13\" to=\"nt13_nt18\" fromLane=\"1\" toLane=\"0\"/>"
        ));
        // A corner: nt1's west neighbour is np20, its south np1.
        assert!(c.contains(
            "<connection from=\"np20_nt1\" to=\"nt1_nt2\" fromLane=\"0\" toLane=\"0\"/>"
        ));
        assert!(
            c.contains("<connection from=\"np1_nt1\" to=\"nt1_nt6\" fromLane=\"0\" toLane=\"0\"/>")
        );
    }
}
