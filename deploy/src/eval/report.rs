//! The evaluation report: `results.json` (the deterministic [`EvalResults`]), `timing.json`,
//! `table.md` (the paper's table shape: one column per task plus the average, rows for
//! success rate and rubric score), `success.svg` (a grouped bar chart, plotters) and the MCAP
//! recordings of every rollout (the sampler's episode writer, one file per task; they open in
//! Foxglove).
//!
//! It must not run trials; it writes what [`super::evaluate`] returns.

use std::path::{Path, PathBuf};

use joyra_sampler::mcap_io::EpisodeWriter;
use plotters::prelude::*;

use super::{Done, EvalError, EvalResults, EvalTiming, Job};
use crate::sim::tasks::Task;

/// Paths of a written report.
#[derive(Debug, Clone, PartialEq)]
pub struct ReportPaths {
    /// `results.json`.
    pub json: PathBuf,
    /// `timing.json`.
    pub timing: PathBuf,
    /// `table.md`.
    pub table: PathBuf,
    /// `success.svg`.
    pub chart: PathBuf,
}

fn out_err(path: &Path) -> impl Fn(String) -> EvalError + '_ {
    move |why| EvalError::Output {
        path: path.to_path_buf(),
        why,
    }
}

/// The paper's display name of a task.
pub fn display_name(task: &str) -> &str {
    match task {
        "headphones" => "Headphones Hanging",
        "mouse" => "Mouse Picking and Placing",
        "cup" => "Cup Discarding",
        "croissant" => "Croissant Toasting",
        "food_scraps" => "Food Scraps Cleaning",
        "remedy" => "Remedy Packaging",
        other => other,
    }
}

/// The Markdown table: columns = tasks + Avg., rows = success (%) and rubric score (%).
pub fn markdown_table(r: &EvalResults) -> String {
    let mut s = format!(
        "Policy `{}` (from `{}`), setting **{}**, {} trials per task, seed {}, embodiment {}, \
         re-planning every {} actions{}, starting-noise scale {}.\n\n",
        &r.policy_digest[..r.policy_digest.len().min(12)],
        r.source_checkpoint,
        r.setting,
        r.trials,
        r.seed,
        r.embodiment,
        r.replan_every,
        r.ensemble
            .map(|m| format!(" with temporal ensembling (m = {m})"))
            .unwrap_or_default(),
        r.noise_scale
    );
    s.push_str(&format!(
        "Scene seeds: {}; the policy was trained on seeds {}.\n\n",
        match &r.split {
            Some(split) => format!("the **{split}** split, from seed {}", r.seed),
            None => format!("from seed {} (no split named)", r.seed),
        },
        r.training_seeds
    ));
    if r.flow_off {
        s.push_str(
            "**A baseline, not the policy's score: the learned flow's output was zeroed** (the \
             hand-written and fitted parts alone).\n\n",
        );
    }
    match r.keypose_oracle.as_deref() {
        Some("use") => s.push_str(
            "**A diagnostic, not the policy's score: the keypose oracle replaced the pixel \
             read-out's prediction** (the expert was told where the demonstration of each scene \
             grasps or releases next).\n\n",
        ),
        Some(_) => s.push_str(
            "The policy's own next keypose (its keyframes' read-out where it has one, else its \
             pixel read-out) was measured against the keypose oracle; the policy ran as without \
             it.\n\n",
        ),
        None => {}
    }
    s.push_str("| Metric |");
    for t in &r.tasks {
        s.push_str(&format!(" {} |", display_name(&t.task)));
    }
    s.push_str(" Avg. |\n|---|");
    for _ in &r.tasks {
        s.push_str("---:|");
    }
    s.push_str("---:|\n| Success (%) |");
    for t in &r.tasks {
        s.push_str(&format!(" {:.1} |", 100.0 * t.success_rate));
    }
    s.push_str(&format!(
        " **{:.1}** |\n| Success, Wilson 95 % |",
        100.0 * r.average_success
    ));
    let (mut ks, mut ns) = (0, 0);
    for t in &r.tasks {
        let k = t.trials.iter().filter(|x| x.success).count();
        let (lo, hi) = super::interval::wilson(k, t.trials.len());
        ks += k;
        ns += t.trials.len();
        s.push_str(&format!(" {:.0}–{:.0} |", 100.0 * lo, 100.0 * hi));
    }
    let (lo, hi) = super::interval::wilson(ks, ns);
    s.push_str(&format!(
        " {:.0}–{:.0} |\n| Score (%) |",
        100.0 * lo,
        100.0 * hi
    ));
    for t in &r.tasks {
        s.push_str(&format!(" {:.1} |", 100.0 * t.mean_score));
    }
    s.push_str(&format!(" **{:.1}** |\n", 100.0 * r.average_score));
    // How near the policy got, for the trials that fail before any rubric item.
    median_row(&mut s, r, "Closest to a grasp site (cm, median)", |x| {
        x.closest_grasp_cm
    });
    median_row(&mut s, r, "… at the start (cm, median)", |x| {
        x.start_grasp_cm
    });
    median_row(&mut s, r, "… at the first close (cm, median)", |x| {
        x.first_close_grasp_cm
    });
    if r.keypose_oracle.is_some() {
        median_row(
            &mut s,
            r,
            "Own next keypose vs the keypose oracle (cm, RMS per trial, median)",
            |x| x.readout_error_cm,
        );
    }
    s.push_str("| Trials with a grasp (%) |");
    let mut rates = Vec::new();
    for t in &r.tasks {
        let n = t.trials.len().max(1) as f64;
        let rate = 100.0 * t.trials.iter().filter(|x| x.grasps > 0).count() as f64 / n;
        rates.push(rate);
        s.push_str(&format!(" {rate:.1} |"));
    }
    let avg = rates.iter().sum::<f64>() / rates.len().max(1) as f64;
    s.push_str(&format!(
        " {avg:.1} |\n\nA grasp needs the hand's tool centre within {:.0} cm of an object's \
         grasp site when the gripper closes. The distances are to the nearest grasp site of any \
         object no hand holds (handles of articulated parts included); \"at the start\" is what \
         holding still gets; \"at the first close\" is that hand's when the policy first \
         commands a gripper to close (trials that never close are left out).\n",
        100.0 * crate::sim::world::CAPTURE_RADIUS_M
    ));
    s
}

/// A table row: per task the median of `f` over its trials, then over every trial.
fn median_row(
    s: &mut String,
    r: &EvalResults,
    label: &str,
    f: impl Fn(&super::TrialResult) -> Option<f64>,
) {
    s.push_str(&format!("| {label} |"));
    let mut all = Vec::new();
    for t in &r.tasks {
        let mut d: Vec<f64> = t.trials.iter().filter_map(&f).collect();
        all.extend_from_slice(&d);
        s.push_str(&format!(" {} |", median_cell(&mut d)));
    }
    s.push_str(&format!(" {} |\n", median_cell(&mut all)));
}

/// The median of `v` to one decimal, or "–" when empty (reports from before the figure).
fn median_cell(v: &mut [f64]) -> String {
    if v.is_empty() {
        return "–".into();
    }
    v.sort_by(f64::total_cmp);
    let m = if v.len() % 2 == 1 {
        v[v.len() / 2]
    } else {
        0.5 * (v[v.len() / 2 - 1] + v[v.len() / 2])
    };
    format!("{m:.1}")
}

/// Draws the grouped bar chart (success and score per task, and the average) as SVG.
pub fn bar_chart(r: &EvalResults, path: &Path) -> Result<(), EvalError> {
    let err = out_err(path);
    let mut labels: Vec<String> = r.tasks.iter().map(|t| t.task.clone()).collect();
    labels.push("avg".into());
    let mut success: Vec<f64> = r.tasks.iter().map(|t| 100.0 * t.success_rate).collect();
    success.push(100.0 * r.average_success);
    let mut score: Vec<f64> = r.tasks.iter().map(|t| 100.0 * t.mean_score).collect();
    score.push(100.0 * r.average_score);
    let n = labels.len();
    let root = SVGBackend::new(path, (900, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "Sim G1, {} setting: success and rubric score (%)",
                r.setting
            ),
            ("sans-serif", 20),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(44)
        .build_cartesian_2d(0f64..n as f64, 0f64..100f64)
        .map_err(|e| err(e.to_string()))?;
    let lbl = labels.clone();
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(n * 2 + 1)
        .x_label_formatter(&move |x| {
            let i = x.floor() as usize;
            if (x - x.floor() - 0.5).abs() < 0.26 && i < lbl.len() {
                lbl[i].clone()
            } else {
                String::new()
            }
        })
        .y_desc("%")
        .draw()
        .map_err(|e| err(e.to_string()))?;
    let blue = RGBColor(52, 101, 164);
    let orange = RGBColor(230, 140, 40);
    chart
        .draw_series(success.iter().enumerate().map(|(i, v)| {
            let x = i as f64;
            Rectangle::new([(x + 0.12, 0.0), (x + 0.48, *v)], blue.filled())
        }))
        .map_err(|e| err(e.to_string()))?
        .label("success")
        .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 10, y + 5)], blue.filled()));
    chart
        .draw_series(score.iter().enumerate().map(|(i, v)| {
            let x = i as f64;
            Rectangle::new([(x + 0.52, 0.0), (x + 0.88, *v)], orange.filled())
        }))
        .map_err(|e| err(e.to_string()))?
        .label("rubric score")
        .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 10, y + 5)], orange.filled()));
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .draw()
        .map_err(|e| err(e.to_string()))?;
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

/// Writes `results.json`, `timing.json`, `table.md` and `success.svg` under `dir`.
pub fn write_report(
    dir: &Path,
    results: &EvalResults,
    timing: &EvalTiming,
) -> Result<ReportPaths, EvalError> {
    std::fs::create_dir_all(dir).map_err(|e| out_err(dir)(e.to_string()))?;
    let paths = ReportPaths {
        json: dir.join("results.json"),
        timing: dir.join("timing.json"),
        table: dir.join("table.md"),
        chart: dir.join("success.svg"),
    };
    let write =
        |p: &Path, bytes: Vec<u8>| std::fs::write(p, bytes).map_err(|e| out_err(p)(e.to_string()));
    let json =
        serde_json::to_vec_pretty(results).map_err(|e| out_err(&paths.json)(e.to_string()))?;
    write(&paths.json, json)?;
    let tj =
        serde_json::to_vec_pretty(timing).map_err(|e| out_err(&paths.timing)(e.to_string()))?;
    write(&paths.timing, tj)?;
    write(&paths.table, markdown_table(results).into_bytes())?;
    bar_chart(results, &paths.chart)?;
    Ok(paths)
}

/// The MCAP file of a task's rollouts under `dir`.
pub fn recording_path(dir: &Path, task: Task) -> PathBuf {
    dir.join(format!("rollouts-{}.mcap", task.name()))
}

pub(crate) fn write_recordings(
    dir: &Path,
    tasks: &[Task],
    jobs: &[Job],
    done: &[Done],
) -> Result<(), EvalError> {
    std::fs::create_dir_all(dir).map_err(|e| out_err(dir)(e.to_string()))?;
    for &task in tasks {
        let path = recording_path(dir, task);
        let err = out_err(&path);
        let mut w = EpisodeWriter::create(&path).map_err(|e| err(e.to_string()))?;
        for d in done.iter().filter(|d| jobs[d.index].task == task) {
            if let Some(ep) = &d.episode {
                if ep.frames.is_empty() {
                    continue;
                }
                w.write_episode(ep).map_err(|e| err(e.to_string()))?;
            }
        }
        w.finish().map_err(|e| err(e.to_string()))?;
    }
    Ok(())
}
