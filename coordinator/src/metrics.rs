//! Per-step metrics and plots of a run: the coordinator appends every [`StepMetrics`] rank 0
//! reports to `<run_dir>/metrics.jsonl` (one JSON object a line, with the generation that ran
//! it), and at each stage's end draws `<run_dir>/plots/stage<S>_loss.svg` (every loss term
//! over the steps) and `<run_dir>/plots/stage<S>_mixture.svg` (each source's actual share of
//! samples beside its target).
//!
//! A step re-run after a resume appears twice in the file; readers keep the last line of
//! each (stage, step), which is the one the final parameters descend from. This module must
//! not talk to workers.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use joyra_wire::StepMetrics;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};

/// An error reading or writing metrics; names the file and line.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MetricsError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A line is not a metrics record (a torn last line after a crash is skipped, not this).
    #[error("{path}:{line}: not a metrics record: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The 1-based line number.
        line: usize,
        /// What serde said.
        message: String,
    },
    /// plotters failed to draw.
    #[error("plot {path}: {message}")]
    Plot {
        /// The image.
        path: PathBuf,
        /// What plotters said.
        message: String,
    },
}

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricsRecord {
    /// When the coordinator received it (ms since the Unix epoch).
    pub unix_ms: u64,
    /// The generation of the group that ran the step.
    pub generation: u64,
    /// The step's metrics.
    #[serde(flatten)]
    pub metrics: StepMetrics,
}

/// The metrics file of a run directory.
pub fn metrics_path(run_dir: &Path) -> PathBuf {
    run_dir.join("metrics.jsonl")
}

/// Appends one record to `<run_dir>/metrics.jsonl` (creating the directory).
pub fn append(run_dir: &Path, record: &MetricsRecord) -> Result<(), MetricsError> {
    let path = metrics_path(run_dir);
    let io = |source| MetricsError::Io {
        path: path.clone(),
        source,
    };
    std::fs::create_dir_all(run_dir).map_err(io)?;
    let mut line = serde_json::to_vec(record).map_err(|e| MetricsError::Parse {
        path: path.clone(),
        line: 0,
        message: e.to_string(),
    })?;
    line.push(b'\n');
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .map_err(io)?;
    f.write_all(&line).map_err(io)
}

/// Reads every record; a torn final line (no newline: the writer died mid-write) is skipped.
pub fn read(path: &Path) -> Result<Vec<MetricsRecord>, MetricsError> {
    let text = std::fs::read_to_string(path).map_err(|source| MetricsError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let complete = text.ends_with('\n');
    let lines: Vec<&str> = text.lines().collect();
    let mut out = Vec::new();
    for (i, l) in lines.iter().enumerate() {
        if l.trim().is_empty() {
            continue;
        }
        match serde_json::from_str::<MetricsRecord>(l) {
            Ok(r) => out.push(r),
            Err(_) if i + 1 == lines.len() && !complete => break,
            Err(e) => {
                return Err(MetricsError::Parse {
                    path: path.to_path_buf(),
                    line: i + 1,
                    message: e.to_string(),
                })
            }
        }
    }
    Ok(out)
}

/// The last record of each (stage, step), in order.
pub fn latest_per_step(records: &[MetricsRecord]) -> BTreeMap<(u8, u64), &MetricsRecord> {
    let mut map = BTreeMap::new();
    for r in records {
        map.insert((r.metrics.stage, r.metrics.step), r);
    }
    map
}

/// Draws the stage's loss and mixture plots into `<run_dir>/plots/`; returns their paths.
pub fn plot_stage(run_dir: &Path, stage: u8) -> Result<Vec<PathBuf>, MetricsError> {
    let records = read(&metrics_path(run_dir))?;
    let latest = latest_per_step(&records);
    let rows: Vec<&MetricsRecord> = latest
        .iter()
        .filter(|((s, _), _)| *s == stage)
        .map(|(_, r)| *r)
        .collect();
    let dir = run_dir.join("plots");
    std::fs::create_dir_all(&dir).map_err(|source| MetricsError::Io {
        path: dir.clone(),
        source,
    })?;
    let loss_path = dir.join(format!("stage{stage}_loss.svg"));
    let mut losses: BTreeMap<&str, Vec<(f64, f64)>> = BTreeMap::new();
    for r in &rows {
        for (k, v) in &r.metrics.losses {
            if v.is_finite() {
                losses
                    .entry(k.as_str())
                    .or_default()
                    .push((r.metrics.step as f64, *v));
            }
        }
    }
    line_chart(
        &loss_path,
        &format!("stage {stage}: loss"),
        "loss",
        &losses
            .iter()
            .map(|(k, v)| (k.to_string(), v.clone()))
            .collect::<Vec<_>>(),
    )?;
    let mix_path = dir.join(format!("stage{stage}_mixture.svg"));
    let mut series: BTreeMap<String, Vec<(f64, f64)>> = BTreeMap::new();
    for r in &rows {
        let total_a: u64 = r.metrics.samples_actual.values().sum();
        let total_t: f64 = r.metrics.samples_target.values().sum();
        for (src, a) in &r.metrics.samples_actual {
            if total_a > 0 {
                series
                    .entry(format!("{src} actual"))
                    .or_default()
                    .push((r.metrics.step as f64, *a as f64 / total_a as f64));
            }
        }
        for (src, t) in &r.metrics.samples_target {
            if total_t > 0.0 {
                series
                    .entry(format!("{src} target"))
                    .or_default()
                    .push((r.metrics.step as f64, t / total_t));
            }
        }
    }
    line_chart(
        &mix_path,
        &format!("stage {stage}: share of samples per source (cumulative)"),
        "share",
        &series.into_iter().collect::<Vec<_>>(),
    )?;
    Ok(vec![loss_path, mix_path])
}

fn line_chart(
    path: &Path,
    title: &str,
    y_label: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> Result<(), MetricsError> {
    let perr = |e: &dyn std::fmt::Display| MetricsError::Plot {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let pts = series.iter().flat_map(|(_, v)| v.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if x0 > x1 {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    if x1 - x0 < 1e-12 {
        x1 = x0 + 1.0;
    }
    if y1 - y0 < 1e-12 {
        y1 = y0 + 1.0;
    }
    let pad = (y1 - y0) * 0.05;
    let root = SVGBackend::new(path, (800, 480)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| perr(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
        .map_err(|e| perr(&e))?;
    chart
        .configure_mesh()
        .x_desc("step")
        .y_desc(y_label)
        .draw()
        .map_err(|e| perr(&e))?;
    // Actual/target pairs of one source share a colour; the target is the thin line.
    let paired = series.iter().any(|(n, _)| n.ends_with(" target"));
    for (i, (name, v)) in series.iter().enumerate() {
        let color = Palette99::pick(if paired { i / 2 } else { i }).to_rgba();
        let style = if name.ends_with("target") {
            color.stroke_width(1)
        } else {
            color.stroke_width(2)
        };
        chart
            .draw_series(LineSeries::new(v.iter().copied(), style))
            .map_err(|e| perr(&e))?
            .label(name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], style));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| perr(&e))?;
    root.present().map_err(|e| perr(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(stage: u8, step: u64, generation: u64, loss: f64) -> MetricsRecord {
        MetricsRecord {
            unix_ms: 0,
            generation,
            metrics: StepMetrics {
                stage,
                step,
                losses: BTreeMap::from([("total".into(), loss)]),
                samples_actual: BTreeMap::from([
                    ("sim".into(), 3 * (step + 1)),
                    ("real".into(), step + 1),
                ]),
                samples_target: BTreeMap::from([
                    ("sim".into(), 3.0 * (step + 1) as f64),
                    ("real".into(), (step + 1) as f64),
                ]),
                grad_norm: 1.0,
                lr: 1e-3,
                samples_per_sec: 10.0,
                comm_fraction: 0.0,
                world_size: 1,
                rank_busy_ms: Vec::new(),
                rank_delay_ms: Vec::new(),
            },
        }
    }

    #[test]
    fn resumed_steps_keep_the_last_record_and_plots_are_drawn() {
        let tmp = tempfile::tempdir().expect("tempdir");
        for r in [
            rec(1, 0, 1, 2.0),
            rec(1, 1, 1, 1.5),
            rec(1, 1, 2, 1.25),
            rec(1, 2, 2, 1.0),
        ] {
            append(tmp.path(), &r).expect("append");
        }
        // A torn last line, as after a crash mid-write, is skipped.
        let path = metrics_path(tmp.path());
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .expect("open");
        f.write_all(b"{\"unix_ms\":1,\"gen").expect("write");
        let all = read(&path).expect("read");
        assert_eq!(all.len(), 4);
        let latest = latest_per_step(&all);
        assert_eq!(latest.len(), 3);
        assert_eq!(latest[&(1, 1)].generation, 2);
        let plots = plot_stage(tmp.path(), 1).expect("plots");
        for p in plots {
            let svg = std::fs::read_to_string(&p).expect("svg");
            assert!(
                svg.contains("<svg") && svg.contains("polyline"),
                "{}",
                p.display()
            );
        }
    }

    #[test]
    fn a_bad_middle_line_is_an_error_naming_it() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let path = metrics_path(tmp.path());
        std::fs::write(&path, "{}\n{\"x\":1}\n").expect("write");
        match read(&path) {
            Err(MetricsError::Parse { line, .. }) => assert_eq!(line, 1),
            other => panic!("wrong result {other:?}"),
        }
    }
}
