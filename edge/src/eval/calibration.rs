//! How well a method's reported sigmas fit its errors, counted by log, and pooled over runs.
//!
//! A log that stays the nearest for a hundred frames is proposed a hundred times with much the
//! same error, so the share of errors within one sigma over a run's estimates is a draw of a
//! few logs' biases, not of hundreds of independent errors. Each [`WithinSigma`] therefore
//! keeps its counts per true log ([`LogShare`]) and gives, beside the shares, their 95 %
//! interval when the logs are drawn again (a bootstrap over logs, [`BOOTSTRAP_DRAWS`] draws
//! with a fixed seed: the same counts give the same interval).
//!
//! `loggrip-edge calibration REPORT.json...` pools the checks of several `eval --json` reports
//! (every log of every run one draw) and prints them with those intervals:
//!
//! ```sh
//! loggrip-edge eval --source sim:dense --seed 10 --method fused --json > dense-10.json
//! loggrip-edge eval --source sim:dense --seed 11 --method fused --json > dense-11.json
//! loggrip-edge calibration dense-10.json dense-11.json
//! ```

use std::path::{Path, PathBuf};

use super::report::{EvalReport, WithinSigma};
use crate::grip::ground::SplitMix;

/// Resamples of the logs behind each interval.
pub const BOOTSTRAP_DRAWS: usize = 2000;
/// Seed of the resampling.
const BOOTSTRAP_SEED: u64 = 0x0068_2768;

/// One true log's estimates and how many of them fell within one sigma (radial, axial,
/// vertical).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct LogShare {
    /// The log's id in its run (ids repeat across pooled runs: each entry is its own draw).
    pub log: u16,
    pub estimates: u64,
    pub within_one: [u64; 3],
}

/// Shares within one sigma (%, radial / axial / vertical) over `logs`: by estimate (every
/// estimate counts once) and by log (each log's own share, averaged). Zeros for none.
pub fn shares_pct(logs: &[LogShare]) -> ([f64; 3], [f64; 3]) {
    let estimates: u64 = logs.iter().map(|l| l.estimates).sum();
    let counted: Vec<&LogShare> = logs.iter().filter(|l| l.estimates > 0).collect();
    if estimates == 0 || counted.is_empty() {
        return ([0.0; 3], [0.0; 3]);
    }
    let by_estimate = std::array::from_fn(|axis| {
        let within: u64 = counted.iter().map(|l| l.within_one[axis]).sum();
        100.0 * within as f64 / estimates as f64
    });
    let by_log = std::array::from_fn(|axis| {
        let sum: f64 = counted
            .iter()
            .map(|l| l.within_one[axis] as f64 / l.estimates as f64)
            .sum();
        100.0 * sum / counted.len() as f64
    });
    (by_estimate, by_log)
}

/// The 95 % intervals (2.5th and 97.5th percentiles, %) of [`shares_pct`]'s two shares when
/// the logs are drawn again with replacement, per axis: by estimate, by log. A single log, or
/// logs that all share the same fractions, give a zero-width interval: the spread between logs
/// is all it measures.
pub fn intervals_95_pct(logs: &[LogShare]) -> ([[f64; 2]; 3], [[f64; 2]; 3]) {
    let counted: Vec<LogShare> = logs.iter().copied().filter(|l| l.estimates > 0).collect();
    if counted.is_empty() {
        return ([[0.0; 2]; 3], [[0.0; 2]; 3]);
    }
    let mut rng = SplitMix(BOOTSTRAP_SEED);
    let mut draws: [Vec<f64>; 6] = std::array::from_fn(|_| Vec::with_capacity(BOOTSTRAP_DRAWS));
    let mut sample = Vec::with_capacity(counted.len());
    for _ in 0..BOOTSTRAP_DRAWS {
        sample.clear();
        sample.extend((0..counted.len()).map(|_| counted[rng.below(counted.len())]));
        let (by_estimate, by_log) = shares_pct(&sample);
        for axis in 0..3 {
            draws[axis].push(by_estimate[axis]);
            draws[3 + axis].push(by_log[axis]);
        }
    }
    let interval = |values: &mut Vec<f64>| {
        values.sort_by(f64::total_cmp);
        let at = |q: f64| values[((q * values.len() as f64) as usize).min(values.len() - 1)];
        [at(0.025), at(0.975)]
    };
    let mut out = [[0.0; 2]; 6];
    for (slot, values) in out.iter_mut().zip(draws.iter_mut()) {
        *slot = interval(values);
    }
    ([out[0], out[1], out[2]], [out[3], out[4], out[5]])
}

impl WithinSigma {
    /// The check of `per_log`'s estimates, with the shares within two sigma (%) and the RMS
    /// of error / sigma, per axis, that only the estimates themselves give.
    pub fn from_logs(per_log: Vec<LogShare>, within_two_pct: [f64; 3], z_rms: [f64; 3]) -> Self {
        let (by_estimate, by_log) = shares_pct(&per_log);
        let (interval, log_interval) = intervals_95_pct(&per_log);
        Self {
            estimates: per_log.iter().map(|l| l.estimates).sum(),
            radial_pct: by_estimate[0],
            axial_pct: by_estimate[1],
            vertical_pct: by_estimate[2],
            within_two_pct,
            z_rms,
            logs: per_log.iter().filter(|l| l.estimates > 0).count() as u64,
            log_weighted_pct: by_log,
            interval_95_pct: interval,
            log_weighted_interval_95_pct: log_interval,
            per_log,
        }
    }
}

/// Why checks could not be pooled.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PoolError {
    /// A check with estimates but no per-log counts: written before `eval` kept them.
    #[error(
        "{what} holds {estimates} estimates but no per-log counts (an `eval` report from before \
         they were kept): rerun `eval --json` to pool it"
    )]
    NoPerLog { what: String, estimates: u64 },
}

/// The checks of several runs as one: every log of every run a draw of its own. The shares
/// within two sigma and the RMS of error / sigma are the runs', weighted by their estimates.
/// `None` among `checks` (a run without such estimates) adds nothing; each check's label
/// names it in errors.
pub fn pool(checks: &[(&str, Option<&WithinSigma>)]) -> Result<Option<WithinSigma>, PoolError> {
    let mut per_log = Vec::new();
    let mut two = [0.0; 3];
    let mut z_squared = [0.0; 3];
    let mut estimates = 0u64;
    for (name, check) in checks {
        let Some(check) = check else { continue };
        let counted: u64 = check.per_log.iter().map(|l| l.estimates).sum();
        if check.estimates > 0 && counted != check.estimates {
            return Err(PoolError::NoPerLog {
                what: (*name).to_owned(),
                estimates: check.estimates,
            });
        }
        per_log.extend_from_slice(&check.per_log);
        let n = check.estimates as f64;
        for axis in 0..3 {
            two[axis] += check.within_two_pct[axis] * n;
            z_squared[axis] += check.z_rms[axis].powi(2) * n;
        }
        estimates += check.estimates;
    }
    if estimates == 0 {
        return Ok(None);
    }
    let n = estimates as f64;
    Ok(Some(WithinSigma::from_logs(
        per_log,
        two.map(|t| t / n),
        z_squared.map(|z| (z / n).sqrt()),
    )))
}

/// Pool the uncertainty calibration of several `eval --json` reports.
///
/// Each true log of each report counts as one draw, so the 95 % intervals say how much the
/// shares within one sigma would move with other logs. Run the reports with the same method
/// and error model; the calibration worlds of docs/evaluation.md ("Calibration") are seeds
/// that the tables do not score.
#[derive(Debug, clap::Args)]
pub struct CalibrationArgs {
    /// Reports written by `loggrip-edge eval --json` (one JSON object each).
    #[arg(required = true, value_name = "REPORT.json")]
    pub reports: Vec<PathBuf>,
    /// The method whose sigmas to pool (one that reports them).
    #[arg(long, default_value = "fused")]
    pub method: String,
    /// Print one JSON object instead of the text.
    #[arg(long)]
    pub json: bool,
}

/// The pooled checks of one method over several reports.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PooledCalibration {
    pub method: String,
    pub reports: usize,
    /// Over the proposals (`within_one_sigma` of each report).
    pub proposals: Option<WithinSigma>,
    /// Over the proposable candidates (`proposable_within_one_sigma`).
    pub proposable: Option<WithinSigma>,
}

/// Why `calibration` could not pool its reports.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    #[error("reading {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path} is not an `eval --json` report: {source}")]
    Parse {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{path} has no method `{method}` (it has: {have})")]
    NoMethod {
        path: PathBuf,
        method: String,
        have: String,
    },
    #[error(
        "no report has sigma checks for `{method}` (it reports no uncertainty, or proposed nothing)"
    )]
    NoSigmas { method: String },
    #[error(transparent)]
    Pool(#[from] PoolError),
}

/// Reads the reports and pools `method`'s checks.
pub fn pool_reports(
    paths: &[PathBuf],
    method: &str,
) -> Result<PooledCalibration, CalibrationError> {
    let mut reports = Vec::with_capacity(paths.len());
    for path in paths {
        reports.push((path.clone(), read_report(path)?));
    }
    let mut proposals = Vec::new();
    let mut proposable = Vec::new();
    let names: Vec<(String, String)> = reports
        .iter()
        .map(|(path, _)| {
            let p = path.display();
            (
                format!("{p}: within_one_sigma"),
                format!("{p}: proposable_within_one_sigma"),
            )
        })
        .collect();
    for ((path, report), (name, proposable_name)) in reports.iter().zip(&names) {
        let Some(m) = report.methods.get(method) else {
            return Err(CalibrationError::NoMethod {
                path: path.clone(),
                method: method.to_owned(),
                have: report
                    .methods
                    .keys()
                    .cloned()
                    .collect::<Vec<_>>()
                    .join(", "),
            });
        };
        proposals.push((name.as_str(), m.within_one_sigma.as_ref()));
        proposable.push((
            proposable_name.as_str(),
            m.proposable_within_one_sigma.as_ref(),
        ));
    }
    let pooled = PooledCalibration {
        method: method.to_owned(),
        reports: reports.len(),
        proposals: pool(&proposals)?,
        proposable: pool(&proposable)?,
    };
    if pooled.proposals.is_none() && pooled.proposable.is_none() {
        return Err(CalibrationError::NoSigmas {
            method: method.to_owned(),
        });
    }
    Ok(pooled)
}

fn read_report(path: &Path) -> Result<EvalReport, CalibrationError> {
    let text = std::fs::read_to_string(path).map_err(|source| CalibrationError::Read {
        path: path.to_owned(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|source| CalibrationError::Parse {
        path: path.to_owned(),
        source,
    })
}

impl PooledCalibration {
    /// The text `calibration` prints.
    pub fn to_text(&self) -> String {
        use std::fmt::Write as _;
        let mut out = String::new();
        let _ = writeln!(
            out,
            "{}: sigmas against errors (machine frame), {} reports pooled, each log of each \
             report one draw; [95 % interval when the logs are drawn again]",
            self.method, self.reports
        );
        for (what, check) in [
            ("proposals", &self.proposals),
            ("proposable candidates", &self.proposable),
        ] {
            let Some(c) = check else {
                let _ = writeln!(out, "{what}: none");
                continue;
            };
            let axes = |shares: [f64; 3], intervals: [[f64; 2]; 3]| {
                ["radial", "axial", "vertical"]
                    .iter()
                    .zip(shares.iter().zip(intervals))
                    .map(|(axis, (s, [lo, hi]))| format!("{axis} {s:.1} % [{lo:.1}, {hi:.1}]"))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            let _ = writeln!(out, "{what}: {} estimates of {} logs", c.estimates, c.logs);
            let shares = [c.radial_pct, c.axial_pct, c.vertical_pct];
            let _ = writeln!(
                out,
                "  within one sigma, by estimate: {}",
                axes(shares, c.interval_95_pct)
            );
            let _ = writeln!(
                out,
                "  within one sigma, by log:      {}",
                axes(c.log_weighted_pct, c.log_weighted_interval_95_pct)
            );
            let _ = writeln!(
                out,
                "  within two sigma: {:.1} / {:.1} / {:.1} %; RMS of error / sigma: {:.2} / \
                 {:.2} / {:.2}",
                c.within_two_pct[0],
                c.within_two_pct[1],
                c.within_two_pct[2],
                c.z_rms[0],
                c.z_rms[1],
                c.z_rms[2]
            );
        }
        out
    }
}

/// Runs `calibration`.
pub fn run(args: &CalibrationArgs) -> anyhow::Result<()> {
    use std::io::Write as _;
    let pooled = pool_reports(&args.reports, &args.method)?;
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    if args.json {
        serde_json::to_writer(&mut out, &pooled)?;
        writeln!(out)?;
    } else {
        write!(out, "{}", pooled.to_text())?;
    }
    out.flush()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn log(log: u16, estimates: u64, within_one: [u64; 3]) -> LogShare {
        LogShare {
            log,
            estimates,
            within_one,
        }
    }

    #[test]
    fn shares_count_estimates_and_logs_apart() {
        // A log proposed 90 times, all within, and one proposed 10 times, none within.
        let logs = [log(1, 90, [90, 45, 0]), log(2, 10, [0, 10, 10])];
        let (by_estimate, by_log) = shares_pct(&logs);
        for (got, want) in by_estimate.iter().zip([90.0, 55.0, 10.0]) {
            assert!((got - want).abs() < 1e-9, "{by_estimate:?}");
        }
        for (got, want) in by_log.iter().zip([50.0, 75.0, 50.0]) {
            assert!((got - want).abs() < 1e-9, "{by_log:?}");
        }
        assert_eq!(shares_pct(&[]), ([0.0; 3], [0.0; 3]));
    }

    #[test]
    fn intervals_measure_how_much_the_logs_disagree() {
        // One log, or logs alike: no spread between logs, a zero-width interval at the share.
        let (one, one_log) = intervals_95_pct(&[log(1, 10, [7, 7, 7])]);
        assert_eq!(one, [[70.0, 70.0]; 3]);
        assert_eq!(one_log, [[70.0, 70.0]; 3]);
        let alike: Vec<LogShare> = (0..20).map(|i| log(i, 10, [7, 7, 7])).collect();
        let (alike, _) = intervals_95_pct(&alike);
        assert_eq!(alike, [[70.0, 70.0]; 3]);
        // Twenty logs, half always within and half never (radial), all 70 % (axial): the
        // radial interval is wide and holds the share, the axial one is a point.
        let split: Vec<LogShare> = (0..20)
            .map(|i| log(i, 10, [if i % 2 == 0 { 10 } else { 0 }, 7, 7]))
            .collect();
        let (by_estimate, by_log) = intervals_95_pct(&split);
        for [lo, hi] in [by_estimate[0], by_log[0]] {
            assert!(lo < 50.0 && hi > 50.0, "{lo} {hi}");
            assert!(hi - lo > 25.0 && hi - lo < 60.0, "{lo} {hi}");
        }
        assert!(
            by_estimate[1].iter().all(|v| (v - 70.0).abs() < 1e-9),
            "{by_estimate:?}"
        );
        // The same counts give the same interval.
        assert_eq!(intervals_95_pct(&split), (by_estimate, by_log));
    }

    #[test]
    fn pooling_counts_every_log_of_every_run() {
        let a = WithinSigma::from_logs(
            vec![log(1, 30, [30, 30, 30]), log(2, 10, [0, 5, 10])],
            [100.0, 90.0, 80.0],
            [0.5, 1.0, 2.0],
        );
        assert_eq!((a.estimates, a.logs), (40, 2));
        assert!((a.radial_pct - 75.0).abs() < 1e-9);
        assert!((a.log_weighted_pct[0] - 50.0).abs() < 1e-9);
        let b = WithinSigma::from_logs(vec![log(1, 60, [0, 60, 30])], [50.0, 60.0, 20.0], [2.0; 3]);
        let pooled = pool(&[("a", Some(&a)), ("none", None), ("b", Some(&b))])
            .unwrap()
            .expect("estimates");
        // Log 1 of each run is its own draw.
        assert_eq!((pooled.estimates, pooled.logs), (100, 3));
        assert!((pooled.radial_pct - 30.0).abs() < 1e-9, "{pooled:?}");
        assert!((pooled.axial_pct - 95.0).abs() < 1e-9, "{pooled:?}");
        // Per log: radial 1, 0, 0; axial 1, 0.5, 1; vertical 1, 1, 0.5.
        let by_log = [100.0 / 3.0, 250.0 / 3.0, 250.0 / 3.0];
        for (got, want) in pooled.log_weighted_pct.iter().zip(by_log) {
            assert!((got - want).abs() < 1e-9, "{pooled:?}");
        }
        // Within two and the RMS, weighted by the estimates: 40 of a, 60 of b.
        assert!((pooled.within_two_pct[0] - 70.0).abs() < 1e-9);
        let z = ((0.25 * 40.0 + 4.0 * 60.0) / 100.0_f64).sqrt();
        assert!((pooled.z_rms[0] - z).abs() < 1e-9);
        assert!(pooled.interval_95_pct[0][0] <= 30.0 && pooled.interval_95_pct[0][1] >= 30.0);
        assert_eq!(pool(&[("none", None)]), Ok(None));
    }

    #[test]
    fn pooling_a_check_without_per_log_counts_is_refused() {
        let mut old = WithinSigma::from_logs(vec![log(1, 5, [5; 3])], [100.0; 3], [0.1; 3]);
        old.per_log.clear();
        let err = pool(&[("old.json: within_one_sigma", Some(&old))]).unwrap_err();
        assert_eq!(
            err,
            PoolError::NoPerLog {
                what: "old.json: within_one_sigma".to_owned(),
                estimates: 5
            }
        );
        assert!(err.to_string().contains("old.json"), "{err}");
    }

    #[test]
    fn reports_are_read_checked_and_pooled() {
        let dir = std::env::temp_dir().join(format!("loggrip-calibration-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut report = EvalReport::default();
        let method = super::super::report::MethodReport {
            within_one_sigma: Some(WithinSigma::from_logs(
                vec![log(3, 4, [4, 2, 0])],
                [100.0; 3],
                [0.5; 3],
            )),
            ..Default::default()
        };
        report.methods.insert("fused".to_owned(), method);
        let good = dir.join("good.json");
        std::fs::write(&good, serde_json::to_string(&report).unwrap()).unwrap();
        let pooled = pool_reports(&[good.clone(), good.clone()], "fused").unwrap();
        let proposals = pooled.proposals.as_ref().expect("proposals");
        assert_eq!(
            (pooled.reports, proposals.estimates, proposals.logs),
            (2, 8, 2)
        );
        assert!((proposals.axial_pct - 50.0).abs() < 1e-9);
        assert!(pooled.proposable.is_none());
        let text = pooled.to_text();
        assert!(text.contains("8 estimates of 2 logs"), "{text}");
        assert!(text.contains("axial 50.0 % [50.0, 50.0]"), "{text}");
        // Errors name the file and what is wrong with it.
        let missing = dir.join("missing.json");
        let err = pool_reports(&[missing], "fused").unwrap_err().to_string();
        assert!(err.contains("missing.json"), "{err}");
        let broken = dir.join("broken.json");
        std::fs::write(&broken, "{\"source\": ").unwrap();
        let err = pool_reports(&[broken], "fused").unwrap_err().to_string();
        assert!(
            err.contains("broken.json") && err.contains("not an `eval --json` report"),
            "{err}"
        );
        let err = pool_reports(std::slice::from_ref(&good), "paper")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("no method `paper`") && err.contains("fused"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
