//! The evaluation's result: the `--json` object ([`EvalReport`], shape fixed by issue 4) and the
//! human-readable tables beside the paper's field numbers ([`EvalReport::to_table`]).
//!
//! JSON (one entry per method run; keys beyond the issue's are marked *extra*):
//!
//! ```text
//! {"source", "segmenter"*, "frames", "source_ms"* {median, p95},
//!  "methods": {"paper": {"estimates", "rmse_m": {radial, axial, vertical},
//!                        "rmse_rad": {roll, yaw}, "max_abs_axial_m"*, "graspable_pct",
//!                        "on_border_pct", "frames_with_proposal"*,
//!                        "stage_ms": {"segment": {median, p95}, "track": {..}, "grip": {..}},
//!                        "skips"* {reason: count},
//!                        "all_candidates"* {estimates, rmse_m, rmse_rad, ...},
//!                        "machine_frame"* {same keys}, "within_one_sigma"* {estimates,
//!                        radial_pct, axial_pct, vertical_pct, within_two_pct [3], z_rms [3],
//!                        logs, log_weighted_pct [3], interval_95_pct [3][2],
//!                        log_weighted_interval_95_pct [3][2], per_log [{log, estimates,
//!                        within_one [3]}]},
//!                        "proposable_within_one_sigma"* {same keys}
//!                        (methods with a sigma only)}}}
//! ```
//!
//! Every number is finite: an experiment without estimates reports zeros and `estimates: 0`.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use super::ErrorSummary;

/// Median and 95th percentile of a stage's time per frame (ms).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StageMs {
    pub median: f64,
    pub p95: f64,
}

/// Median (mean of the middle two for an even count) and nearest-rank 95th percentile of
/// `values_ms`, which it sorts; zeros when empty. Non-finite values are ignored.
pub fn percentile_stat(values_ms: &mut Vec<f64>) -> StageMs {
    values_ms.retain(|v| v.is_finite());
    if values_ms.is_empty() {
        return StageMs::default();
    }
    values_ms.sort_by(f64::total_cmp);
    let n = values_ms.len();
    let median = if n % 2 == 1 {
        values_ms[n / 2]
    } else {
        f64::midpoint(values_ms[n / 2 - 1], values_ms[n / 2])
    };
    // Nearest rank: the smallest value with at least 95 % of the values at or below it.
    let rank = (n * 95).div_ceil(100).max(1);
    StageMs {
        median,
        p95: values_ms[rank - 1],
    }
}

/// Per-stage times (the segment and track stages are shared by every method of a run).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StageTimes {
    pub segment: StageMs,
    pub track: StageMs,
    /// This method's grip estimation (cloud view, estimates, selection).
    pub grip: StageMs,
}

/// Position RMSEs in the log frame (m).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RmseM {
    pub radial: f64,
    pub axial: f64,
    pub vertical: f64,
}

/// Orientation RMSEs (rad).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RmseRad {
    pub roll: f64,
    pub yaw: f64,
}

/// The paper's accuracy figures over a set of estimates.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AccuracyReport {
    pub estimates: u64,
    pub rmse_m: RmseM,
    pub rmse_rad: RmseRad,
    pub max_abs_axial_m: f64,
    pub graspable_pct: f64,
    pub on_border_pct: f64,
}

impl From<&ErrorSummary> for AccuracyReport {
    fn from(s: &ErrorSummary) -> Self {
        Self {
            estimates: s.estimates,
            rmse_m: RmseM {
                radial: s.rmse_radial_m,
                axial: s.rmse_axial_m,
                vertical: s.rmse_vertical_m,
            },
            rmse_rad: RmseRad {
                roll: s.rmse_roll_rad,
                yaw: s.rmse_yaw_rad,
            },
            max_abs_axial_m: s.max_abs_axial_m,
            graspable_pct: s.graspable_pct,
            on_border_pct: s.on_border_pct,
        }
    }
}

/// One method's results.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MethodReport {
    /// Over the proposals (at most one per frame), as the paper counts.
    #[serde(flatten)]
    pub accuracy: AccuracyReport,
    /// Frames with a proposal (= `estimates` + unscored proposals).
    pub frames_with_proposal: u64,
    pub stage_ms: StageTimes,
    /// Skipped frames / instances / proposals by reason (grip stage: [`crate::grip::SkipReason`]
    /// names; evaluation: [`super::pipeline::skip`]).
    pub skips: BTreeMap<String, u64>,
    /// Over every candidate estimate (several per frame): NOT the paper's count.
    pub all_candidates: AccuracyReport,
    /// The proposals again, in the machine's frame: each estimate taken back into the camera
    /// with the frame's (drifting) SLAM pose and out with the true pose, so SLAM drift, which
    /// moves estimate and machine alike and which the crane never sees, is left out. Zeros when
    /// the source has no true poses.
    #[serde(default)]
    pub machine_frame: AccuracyReport,
    /// For a method that reports its uncertainty: the share of proposal errors (machine frame)
    /// within one reported sigma, per axis (about 68 % when the sigmas are calibrated).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub within_one_sigma: Option<WithinSigma>,
    /// The same for every candidate sure enough to be proposed (its grasp probability and
    /// sigmas pass the method's thresholds), at any range and in every frame, where a proposal
    /// is also the nearest within the working range: the proposals dwell on the nearest log,
    /// these cover every log the method was sure enough of.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub proposable_within_one_sigma: Option<WithinSigma>,
    /// For a method that proposes bundle grips: how many, how big, how many would hold.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bundles: Option<BundleReport>,
}

/// The bundle grips a method proposed (frames whose proposal was a bundle), judged against the
/// true logs with the crane hook's test (`sim::crane::frustum_held`).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BundleReport {
    /// Frames whose proposal was a bundle.
    pub proposed: u64,
    /// Mean logs per proposed bundle.
    pub mean_logs: f64,
    /// Share of the proposed bundles whose placement holds as many true logs as it has members
    /// (world frame, SLAM pose).
    pub all_held_pct: f64,
    /// The same with the placement taken into the machine's frame (SLAM drift removed).
    pub all_held_machine_pct: f64,
}

/// `eval --hook`: the crane hook grips what the method proposes, as an operator approving every
/// proposal the edge judges graspable would, and counts the logs lifted.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HookReport {
    /// Capture time one grip takes (s): no new grip before it has passed.
    pub cycle_s: f64,
    /// Grips attempted.
    pub grips: u64,
    /// Of them, bundle grips.
    pub bundle_grips: u64,
    /// Logs lifted in all.
    pub logs_lifted: u64,
    /// Grips that lifted nothing.
    pub missed: u64,
    pub logs_at_start: u64,
    pub logs_left: u64,
}

/// Calibration of a method's reported uncertainty (built by [`WithinSigma::from_logs`]; pooled
/// over runs by [`super::calibration::pool`]).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WithinSigma {
    pub estimates: u64,
    pub radial_pct: f64,
    pub axial_pct: f64,
    pub vertical_pct: f64,
    /// Share within two sigma (95 % for normal errors), radial / axial / vertical.
    #[serde(default)]
    pub within_two_pct: [f64; 3],
    /// Root mean square of error / sigma, radial / axial / vertical: 1 when the sigmas match
    /// the errors' spread, above 1 where they are too small. With heavy-tailed errors (most
    /// small, a few large) it can be near 1 while more than 68 % fall within one sigma.
    #[serde(default)]
    pub z_rms: [f64; 3],
    /// True logs among the estimates.
    #[serde(default)]
    pub logs: u64,
    /// Share within one sigma with each true log weighted equally (each log's own share,
    /// averaged over the logs), radial / axial / vertical. A log proposed in a hundred frames
    /// counts a hundred times in the shares above, and its errors are much the same in each:
    /// this one counts the logs as the independent draws they are.
    #[serde(default)]
    pub log_weighted_pct: [f64; 3],
    /// 95 % interval (%, low and high, radial / axial / vertical) of the shares within one
    /// sigma above (`radial_pct` ...) when the logs are drawn again with replacement (a
    /// bootstrap over logs): how far other logs could move them.
    #[serde(default)]
    pub interval_95_pct: [[f64; 2]; 3],
    /// The same for `log_weighted_pct`.
    #[serde(default)]
    pub log_weighted_interval_95_pct: [[f64; 2]; 3],
    /// The counts behind the shares, per true log (empty in reports written before they were
    /// kept). `loggrip-edge calibration` pools them over runs.
    #[serde(default)]
    pub per_log: Vec<super::calibration::LogShare>,
}

/// The result of one `eval` run.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EvalReport {
    pub source: String,
    pub segmenter: String,
    /// Frames read.
    pub frames: u64,
    /// Time to produce a frame (render + stereo model, or read a recording): not a pipeline
    /// stage, reported so run times can be explained.
    pub source_ms: StageMs,
    /// By method name.
    pub methods: BTreeMap<String, MethodReport>,
    /// With `--hook`: what the crane lifted.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hook: Option<HookReport>,
}

/// The paper's field results for one experiment (METHOD.md, "Headline numbers").
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PaperNumbers {
    pub experiment: &'static str,
    pub estimates: u64,
    pub rmse_m: RmseM,
    pub rmse_rad: RmseRad,
    /// `None` where the paper gives none (dense).
    pub max_abs_axial_m: Option<f64>,
    pub graspable_pct: f64,
}

/// The paper's numbers for `sim:sparse`, `sim:dense`, `sim:unorganized`.
pub fn paper_numbers(source_label: &str) -> Option<PaperNumbers> {
    let experiment = source_label.strip_prefix("sim:")?;
    let n = |estimates, m: [f64; 3], r: [f64; 2], max, graspable_pct| PaperNumbers {
        experiment: match experiment {
            "sparse" => "sparse",
            "dense" => "dense",
            _ => "unorganized",
        },
        estimates,
        rmse_m: RmseM {
            radial: m[0],
            axial: m[1],
            vertical: m[2],
        },
        rmse_rad: RmseRad {
            roll: r[0],
            yaw: r[1],
        },
        max_abs_axial_m: max,
        graspable_pct,
    };
    match experiment {
        "sparse" => Some(n(
            142,
            [0.162, 1.526, 0.140],
            [0.249, 0.533],
            Some(2.052),
            52.1,
        )),
        "dense" => Some(n(108, [0.384, 0.271, 0.119], [0.231, 0.617], None, 36.1)),
        "unorganized" => Some(n(
            86,
            [0.764, 1.022, 0.194],
            [0.274, 0.288],
            Some(3.175),
            58.1,
        )),
        _ => None,
    }
}

impl EvalReport {
    /// The tables as text: one column per method, the paper's field numbers beside them when the
    /// source is one of the three built-in experiments.
    // One row per figure, in the order printed.
    #[allow(clippy::too_many_lines)]
    pub fn to_table(&self) -> String {
        let paper = paper_numbers(&self.source);
        let names: Vec<&String> = self.methods.keys().collect();
        let mut header = vec![String::new()];
        header.extend(names.iter().map(|n| (*n).clone()));
        if let Some(p) = &paper {
            header.push(format!("paper, field ({})", p.experiment));
        }
        let mut rows: Vec<Vec<String>> = vec![header];
        let acc = |f: &dyn Fn(&AccuracyReport) -> String, pf: Option<String>, label: &str| {
            let mut row = vec![label.to_owned()];
            row.extend(self.methods.values().map(|m| f(&m.accuracy)));
            if paper.is_some() {
                row.push(pf.unwrap_or_else(|| "-".to_owned()));
            }
            row
        };
        let m3 = |v: f64| format!("{v:.3}");
        rows.push(acc(
            &|a| a.estimates.to_string(),
            paper.map(|p| p.estimates.to_string()),
            "estimates (proposals)",
        ));
        rows.push(acc(
            &|a| m3(a.rmse_m.radial),
            paper.map(|p| m3(p.rmse_m.radial)),
            "RMSE radial (m)",
        ));
        rows.push(acc(
            &|a| m3(a.rmse_m.axial),
            paper.map(|p| m3(p.rmse_m.axial)),
            "RMSE axial (m)",
        ));
        rows.push(acc(
            &|a| m3(a.rmse_m.vertical),
            paper.map(|p| m3(p.rmse_m.vertical)),
            "RMSE vertical (m)",
        ));
        rows.push(acc(
            &|a| m3(a.rmse_rad.roll),
            paper.map(|p| m3(p.rmse_rad.roll)),
            "RMSE roll (rad)",
        ));
        rows.push(acc(
            &|a| m3(a.rmse_rad.yaw),
            paper.map(|p| m3(p.rmse_rad.yaw)),
            "RMSE yaw (rad)",
        ));
        rows.push(acc(
            &|a| m3(a.max_abs_axial_m),
            paper.and_then(|p| p.max_abs_axial_m.map(m3)),
            "max |axial| (m)",
        ));
        rows.push(acc(
            &|a| format!("{:.1}", a.graspable_pct),
            paper.map(|p| format!("{:.1}", p.graspable_pct)),
            "graspable (%)",
        ));
        rows.push(acc(
            &|a| format!("{:.1}", a.on_border_pct),
            None,
            "on the border (%)",
        ));
        let machine = |label: &str, f: &dyn Fn(&AccuracyReport) -> String| {
            let mut row = vec![label.to_owned()];
            row.extend(self.methods.values().map(|m| f(&m.machine_frame)));
            if paper.is_some() {
                row.push("-".to_owned());
            }
            row
        };
        rows.push(machine("machine frame: RMSE radial (m)", &|a| {
            m3(a.rmse_m.radial)
        }));
        rows.push(machine("machine frame: RMSE axial (m)", &|a| {
            m3(a.rmse_m.axial)
        }));
        rows.push(machine("machine frame: RMSE vertical (m)", &|a| {
            m3(a.rmse_m.vertical)
        }));
        rows.push(machine("machine frame: graspable (%)", &|a| {
            format!("{:.1}", a.graspable_pct)
        }));
        self.push_stage_rows(&mut rows, paper.is_some());

        let mut out = String::new();
        let _ = writeln!(
            out,
            "eval: {}, {} frames, segmenter {}; source (render/read) {:.1} / {:.1} ms per frame",
            self.source, self.frames, self.segmenter, self.source_ms.median, self.source_ms.p95
        );
        push_table(&mut out, &rows);
        let _ = writeln!(
            out,
            "(world frame: the estimates as made, through the SLAM poses; machine frame: each \
             taken back into the camera through its SLAM pose and out through the true pose,\n \
             which removes the drift, as the paper did for its unorganized run by measuring \
             the chassis with a total station)"
        );
        if paper.is_some() {
            let _ = writeln!(
                out,
                "(paper: 183 ms per frame in total on an i9-10900K + RTX 3090, 147 ms segmentation \
                 + tracking, 35 ms grip estimation)"
            );
        }
        self.push_method_notes(&mut out);
        if let Some(h) = &self.hook {
            let _ = writeln!(
                out,
                "hook ({} s a grip): {} grips ({} bundles), {} logs lifted ({:.2} a grip), {} \
                 missed; logs {} at the start, {} left",
                h.cycle_s,
                h.grips,
                h.bundle_grips,
                h.logs_lifted,
                if h.grips > 0 {
                    h.logs_lifted as f64 / h.grips as f64
                } else {
                    0.0
                },
                h.missed,
                h.logs_at_start,
                h.logs_left
            );
        }
        if let (Some(p), Some(f)) = (self.methods.get("paper"), self.methods.get("fused"))
            && f.accuracy.estimates > 0
        {
            let ratio = |a: f64, b: f64| {
                if b > 0.0 {
                    format!("{:.1}", a / b)
                } else {
                    "-".to_owned()
                }
            };
            let (pa, fa) = (&p.accuracy.rmse_m, &f.accuracy.rmse_m);
            let (pm, fm) = (&p.machine_frame.rmse_m, &f.machine_frame.rmse_m);
            let _ = writeln!(
                out,
                "paper / fused RMSE: radial {}, axial {}, vertical {} (machine frame: {}, {}, {})",
                ratio(pa.radial, fa.radial),
                ratio(pa.axial, fa.axial),
                ratio(pa.vertical, fa.vertical),
                ratio(pm.radial, fm.radial),
                ratio(pm.axial, fm.axial),
                ratio(pm.vertical, fm.vertical),
            );
        }
        out
    }

    fn push_stage_rows(&self, rows: &mut Vec<Vec<String>>, with_paper: bool) {
        let stage = |label: &str, f: &dyn Fn(&MethodReport) -> StageMs| {
            let mut row = vec![label.to_owned()];
            row.extend(self.methods.values().map(|m| {
                let s = f(m);
                format!("{:.2} / {:.2}", s.median, s.p95)
            }));
            if with_paper {
                row.push("-".to_owned());
            }
            row
        };
        rows.push(stage("segment ms (median / p95)", &|m| m.stage_ms.segment));
        rows.push(stage("track ms (median / p95)", &|m| m.stage_ms.track));
        rows.push(stage("grip ms (median / p95)", &|m| m.stage_ms.grip));
    }

    fn push_method_notes(&self, out: &mut String) {
        for (name, m) in &self.methods {
            let a = &m.all_candidates;
            let _ = writeln!(
                out,
                "{name}, every candidate estimate (not the paper's count): {} estimates, RMSE \
                 radial / axial / vertical {:.3} / {:.3} / {:.3} m, roll / yaw {:.3} / {:.3} rad, \
                 graspable {:.1} %, on the border {:.1} %",
                a.estimates,
                a.rmse_m.radial,
                a.rmse_m.axial,
                a.rmse_m.vertical,
                a.rmse_rad.roll,
                a.rmse_rad.yaw,
                a.graspable_pct,
                a.on_border_pct
            );
            let checks = [
                ("proposals", &m.within_one_sigma),
                ("proposable candidates", &m.proposable_within_one_sigma),
            ];
            for (what, check) in checks {
                if let Some(c) = check {
                    let _ = writeln!(
                        out,
                        "{name}, errors within one reported sigma (machine frame, {} {what}): \
                         radial {:.1} %, axial {:.1} %, vertical {:.1} %; within two: {:.1} / \
                         {:.1} / {:.1} %; RMS of error / sigma: {:.2} / {:.2} / {:.2}; each of \
                         the {} logs weighted equally: {:.1} / {:.1} / {:.1} %",
                        c.estimates,
                        c.radial_pct,
                        c.axial_pct,
                        c.vertical_pct,
                        c.within_two_pct[0],
                        c.within_two_pct[1],
                        c.within_two_pct[2],
                        c.z_rms[0],
                        c.z_rms[1],
                        c.z_rms[2],
                        c.logs,
                        c.log_weighted_pct[0],
                        c.log_weighted_pct[1],
                        c.log_weighted_pct[2]
                    );
                }
            }
            if let Some(b) = &m.bundles {
                let _ = writeln!(
                    out,
                    "{name}, bundle grips proposed: {} ({:.2} logs each), holding every member \
                     {:.1} % (machine frame {:.1} %)",
                    b.proposed, b.mean_logs, b.all_held_pct, b.all_held_machine_pct
                );
            }
            let skips: Vec<String> = m.skips.iter().map(|(k, v)| format!("{k} {v}")).collect();
            let _ = writeln!(
                out,
                "{name}, skipped: {}",
                if skips.is_empty() {
                    "nothing".to_owned()
                } else {
                    skips.join(", ")
                }
            );
        }
    }
}

fn push_table(out: &mut String, rows: &[Vec<String>]) {
    let columns = rows.iter().map(Vec::len).max().unwrap_or(0);
    let widths: Vec<usize> = (0..columns)
        .map(|c| {
            rows.iter()
                .filter_map(|r| r.get(c))
                .map(|s| s.chars().count())
                .max()
                .unwrap_or(0)
        })
        .collect();
    for row in rows {
        let mut line = String::new();
        for (c, cell) in row.iter().enumerate() {
            if c == 0 {
                let _ = write!(line, "{cell:<w$}", w = widths[c]);
            } else {
                let _ = write!(line, "  {cell:>w$}", w = widths[c]);
            }
        }
        let _ = writeln!(out, "{}", line.trim_end());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_and_p95() {
        let mut v: Vec<f64> = (1..=100).map(f64::from).collect();
        v.reverse();
        let s = percentile_stat(&mut v);
        assert!((s.median - 50.5).abs() < 1e-12);
        assert!((s.p95 - 95.0).abs() < 1e-12);
        let s = percentile_stat(&mut vec![3.0, f64::NAN, 1.0, 2.0]);
        assert!((s.median - 2.0).abs() < 1e-12 && (s.p95 - 3.0).abs() < 1e-12);
        assert_eq!(percentile_stat(&mut Vec::new()), StageMs::default());
    }

    #[test]
    fn json_shape_is_the_issues() {
        let mut report = EvalReport {
            source: "sim:dense".into(),
            segmenter: "oracle".into(),
            frames: 3,
            ..EvalReport::default()
        };
        report
            .methods
            .insert("paper".into(), MethodReport::default());
        let v = serde_json::to_value(&report).expect("json");
        let paper = &v["methods"]["paper"];
        for key in ["estimates", "graspable_pct", "on_border_pct"] {
            assert!(paper[key].is_number(), "{key}");
        }
        for key in ["radial", "axial", "vertical"] {
            assert!(paper["rmse_m"][key].is_number(), "{key}");
        }
        for key in ["roll", "yaw"] {
            assert!(paper["rmse_rad"][key].is_number(), "{key}");
        }
        for stage in ["segment", "track", "grip"] {
            for key in ["median", "p95"] {
                assert!(paper["stage_ms"][stage][key].is_number(), "{stage} {key}");
            }
        }
        assert_eq!(v["source"], "sim:dense");
        assert_eq!(v["frames"], 3);
        let table = report.to_table();
        assert!(table.contains("paper, field (dense)"), "{table}");
        assert!(table.contains("RMSE axial (m)"));
    }

    #[test]
    fn paper_numbers_for_the_three_experiments() {
        assert_eq!(paper_numbers("sim:sparse").map(|p| p.estimates), Some(142));
        assert_eq!(paper_numbers("sim:dense").map(|p| p.estimates), Some(108));
        let u = paper_numbers("sim:unorganized").expect("unorganized");
        assert_eq!((u.experiment, u.estimates), ("unorganized", 86));
        assert!(paper_numbers("sim:custom.toml").is_none());
        assert!(paper_numbers("/tmp/rec").is_none());
    }
}
