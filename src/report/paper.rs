//! The paper's published numbers, transcribed once here so that every
//! table can show them beside ours. Source: /work/shared/paper.tex (the
//! tables named on each item) and docs/model.md section 8. All are for N = 8
//! vehicles, the catchup and slowdown scenarios of the CACC environment.

/// Evaluation reward, paper Table I (`tab:benchmarks_multi`):
/// `(scenario, algorithm label, reward)`.
pub const TABLE_I: &[(&str, &str, f64)] = &[
    ("catchup", "IA2C", -241.38),
    ("catchup", "FPrint", -198.93),
    ("catchup", "ConseNet", -94.67),
    ("catchup", "NeurComm", -301.41),
    ("catchup", "CommNet", -397.55),
    ("catchup", "DIAL", -227.68),
    ("catchup", "MACACC", -50.44),
    ("slowdown", "IA2C", -2103.38),
    ("slowdown", "FPrint", -1470.41),
    ("slowdown", "ConseNet", -1746.43),
    ("slowdown", "NeurComm", -1912.23),
    ("slowdown", "CommNet", -2590.72),
    ("slowdown", "DIAL", -1933.27),
    ("slowdown", "MACACC", -492.30),
];

/// Temporal averages, paper Table II (`tab:benchmarks_metrics`):
/// `(scenario, algorithm, avg headway m, avg velocity m/s, collisions of
/// 50)`. The paper prints "-" for IA2C's slowdown averages (every episode
/// collided): None.
/// A row of Table II or IV: `(scenario, algorithm, avg headway m, avg
/// velocity m/s, collisions of 50)`.
pub type MetricRow = (&'static str, &'static str, Option<f64>, Option<f64>, u32);

pub const TABLE_II: &[MetricRow] = &[
    ("catchup", "IA2C", Some(19.43), Some(15.00), 0),
    ("catchup", "FPrint", Some(20.02), Some(15.34), 0),
    ("catchup", "ConseNet", Some(20.28), Some(15.30), 0),
    ("catchup", "NeurComm", Some(21.77), Some(15.04), 0),
    ("catchup", "CommNet", Some(22.38), Some(15.01), 0),
    ("catchup", "DIAL", Some(21.86), Some(15.01), 0),
    ("catchup", "MACACC", Some(19.91), Some(15.32), 0),
    ("slowdown", "IA2C", None, None, 50),
    ("slowdown", "FPrint", Some(15.16), Some(13.10), 14),
    ("slowdown", "ConseNet", Some(9.23), Some(8.08), 29),
    ("slowdown", "NeurComm", Some(11.45), Some(10.32), 22),
    ("slowdown", "CommNet", Some(4.90), Some(4.18), 38),
    ("slowdown", "DIAL", Some(9.71), Some(8.91), 26),
    ("slowdown", "MACACC", Some(20.44), Some(16.61), 0),
];

/// The paper's number of evaluation episodes (Tables II and IV count
/// collisions out of these).
pub const EVAL_EPISODES: u32 = 50;

/// Training seeds behind each of the paper's values (its values are their
/// means; it gives no spread).
pub const SEEDS: usize = 3;

/// Reward on unseen initial conditions, paper Table III (`tab:iii`;
/// catchup a in [2.5, 3.5], slowdown b in [0.5, 1.5]). The paper's
/// "MACACC (1)" is QMACACC(1).
pub const TABLE_III: &[(&str, &str, f64)] = &[
    ("catchup", "ConseNet", -569.12),
    ("catchup", "FPrint", -982.58),
    ("catchup", "QMACACC(1)", -173.32),
    ("catchup", "MACACC", -167.34),
    ("slowdown", "ConseNet", -621.19),
    ("slowdown", "FPrint", -560.22),
    ("slowdown", "QMACACC(1)", -224.41),
    ("slowdown", "MACACC", -153.22),
];

/// Temporal averages on unseen initial conditions, paper Table IV
/// (`tab:iv`), same layout as [`TABLE_II`].
pub const TABLE_IV: &[MetricRow] = &[
    ("catchup", "ConseNet", Some(14.82), Some(10.82), 15),
    ("catchup", "FPrint", Some(12.51), Some(9.28), 20),
    ("catchup", "QMACACC(1)", Some(20.8), Some(15.65), 0),
    ("catchup", "MACACC", Some(20.5), Some(15.7), 0),
    ("slowdown", "ConseNet", Some(17.92), Some(13.02), 10),
    ("slowdown", "FPrint", Some(16.34), Some(12.3), 6),
    ("slowdown", "QMACACC(1)", Some(18.99), Some(14.28), 2),
    ("slowdown", "MACACC", Some(20.54), Some(14.8), 0),
];

/// QMACACC(1)'s control performance as a percentage of unquantized
/// MACACC's (paper section V-C, text of Fig. 6): `(scenario, n, %)`.
pub const QUANT_PERCENT: &[(&str, u32, f64)] = &[("catchup", 1, 98.63), ("slowdown", 1, 64.64)];

/// QMACACC(1) sends 12.5% of the full-precision bits (paper section V-C),
/// i.e. 4 of 32 bits per parameter: `(n, fraction)`.
pub const QUANT_BIT_FRACTION: &[(u32, f64)] = &[(1, 0.125)];

/// The reference's ATSC training curves at 1M steps (docs/model.md section 9, read
/// off its plot; SUMO 1.2): mean per-step training reward. None is given
/// for MACACC or QMACACC(n).
pub const ATSC_CURVE_1M: &[(&str, f64)] = &[
    ("IA2C", -520.0),
    ("FPrint", -620.0),
    ("ConseNet", -650.0),
    ("NeurComm", -390.0),
    ("CommNet", -420.0),
    ("DIAL", -490.0),
];

/// Where the reference's ATSC curves start (docs/model.md section 9).
pub const ATSC_CURVE_START: f64 = -700.0;

/// The reference's 1M-step ATSC curve value of `algorithm`.
pub fn find_atsc_curve(algorithm: &str) -> Option<f64> {
    ATSC_CURVE_1M
        .iter()
        .find(|(a, _)| *a == algorithm)
        .map(|t| t.1)
}

/// The paper's algorithm order (Table I columns).
pub const ALGORITHMS: [&str; 7] = [
    "IA2C", "FPrint", "ConseNet", "NeurComm", "CommNet", "DIAL", "MACACC",
];

/// The platoon sizes the paper studies (section V-D, Fig. 7; curves only,
/// no table of numbers).
pub const PLATOON_SIZES: [usize; 3] = [2, 8, 12];

/// The quantization levels of the paper (Figs. 5 and 6).
pub const QUANT_LEVELS: [u32; 3] = [1, 2, 4];

/// Look a `(scenario, algorithm)` value up in one of the tables.
pub fn find<T: Copy>(table: &[(&str, &str, T)], scenario: &str, algorithm: &str) -> Option<T> {
    table
        .iter()
        .find(|(s, a, _)| *s == scenario && *a == algorithm)
        .map(|t| t.2)
}

/// A row of Table II or IV: `(headway, velocity, collisions)`.
pub type Metrics = (Option<f64>, Option<f64>, u32);

/// Look a `(scenario, algorithm)` row of Table II or IV up.
pub fn find_metrics(table: &[MetricRow], scenario: &str, algorithm: &str) -> Option<Metrics> {
    table
        .iter()
        .find(|(s, a, ..)| *s == scenario && *a == algorithm)
        .map(|t| (t.2, t.3, t.4))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::Algorithm;

    /// The tables are transcribed under the paper's printed names; each must
    /// be one of our algorithms' paper names, or its row would silently
    /// never meet a run.
    #[test]
    fn every_transcribed_name_is_an_algorithms_paper_name() {
        let ours: Vec<String> = Algorithm::ALL
            .iter()
            .flat_map(|a| [a.paper_name(0), a.paper_name(1)])
            .collect();
        let names = TABLE_I
            .iter()
            .map(|r| r.1)
            .chain(TABLE_II.iter().map(|r| r.1))
            .chain(TABLE_III.iter().map(|r| r.1))
            .chain(TABLE_IV.iter().map(|r| r.1))
            .chain(ATSC_CURVE_1M.iter().map(|r| r.0))
            .chain(ALGORITHMS);
        for n in names {
            assert!(
                ours.iter().any(|o| o == n),
                "`{n}` is no algorithm's paper name"
            );
        }
    }
}
