//! Figures of the simulated world: sim steps/s without rendering (the expert's own rollout
//! ticks, and a hold-still policy as the peer) and the scripted experts' success table over
//! seeds per task, Easy and Hard, with the failed seeds listed.
//!
//! `cargo bench -p joyra-deploy --bench sim` (100 seeds); `SIM_BENCH_SEEDS=10` for fewer;
//! `SIM_BENCH_TASKS=cup,mouse` and `SIM_BENCH_EMBODIMENT=single_arm_gripper` to narrow it.

use std::time::Instant;

use joyra_deploy::sim::env::{Env, EnvConfig};
use joyra_deploy::sim::expert::{rollout, supported, ExpertOptions};
use joyra_deploy::sim::tasks::{Setting, Task};
use joyra_model::action_space::Embodiment;

fn main() {
    let seeds: u64 = std::env::var("SIM_BENCH_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(100);
    let tasks: Vec<Task> = match std::env::var("SIM_BENCH_TASKS") {
        Ok(list) => list.split(',').filter_map(|t| t.parse().ok()).collect(),
        Err(_) => Task::ALL.to_vec(),
    };
    let embodiment = std::env::var("SIM_BENCH_EMBODIMENT")
        .ok()
        .and_then(|e| Embodiment::from_name(&e))
        .unwrap_or(Embodiment::G1Gripper);

    // Steps/s without rendering: a hold-still policy (the IK at its fixed point exits early) and
    // a sway policy (both arms tracking a moving target, so every tick solves 3 QPs per arm).
    for (label, sway) in [
        ("hold-still", false),
        ("sway (IK active, 3 QP/arm/tick)", true),
    ] {
        let mut rates = Vec::new();
        for seed in 0..5 {
            let mut env = match Env::new(EnvConfig::new(
                Task::Croissant,
                Setting::Easy,
                seed,
                Embodiment::G1Gripper,
            )) {
                Ok(e) => e,
                Err(e) => {
                    eprintln!("env: {e}");
                    return;
                }
            };
            let base = env.state();
            let n = 400;
            let t = Instant::now();
            for k in 0..n {
                let mut a = base;
                if sway {
                    let d = 0.03 * (k as f32 / 8.0).sin();
                    a[0] += d;
                    a[7] -= d;
                }
                if env.step(&a).is_err() {
                    break;
                }
            }
            rates.push(n as f64 / t.elapsed().as_secs_f64());
        }
        rates.sort_by(|a, b| a.total_cmp(b));
        println!(
            "sim steps/s without rendering, G1 two arms, {label}, median of 5 runs of 400: {:.0}",
            rates[2]
        );
    }

    println!(
        "\nexpert success, {} seeds per cell, embodiment {}",
        seeds,
        embodiment.name()
    );
    println!("| task | easy | hard | median expert steps/s | failed seeds (easy / hard) |");
    println!("|---|---|---|---|---|");
    let opts = ExpertOptions {
        record_scenes: false,
        ..ExpertOptions::default()
    };
    for task in tasks {
        if !supported(task, embodiment) {
            println!("| {} | n/a | n/a | - | needs two arms |", task.name());
            continue;
        }
        let mut cells = Vec::new();
        let mut failed = Vec::new();
        let mut rates = Vec::new();
        for setting in Setting::ALL {
            let mut ok = 0;
            let mut f = Vec::new();
            for seed in 0..seeds {
                let cfg = EnvConfig::new(task, setting, seed, embodiment);
                let t = Instant::now();
                match rollout(&cfg, &opts) {
                    Ok(r) => {
                        rates.push(r.frames.len() as f64 / t.elapsed().as_secs_f64());
                        if r.success {
                            ok += 1;
                        } else {
                            f.push(seed);
                        }
                    }
                    Err(e) => {
                        eprintln!("{} {} seed {seed}: {e}", task.name(), setting.name());
                        f.push(seed);
                    }
                }
            }
            cells.push(format!("{:.0}%", 100.0 * ok as f64 / seeds as f64));
            failed.push(format!("{f:?}"));
        }
        rates.sort_by(|a, b| a.total_cmp(b));
        let med = rates.get(rates.len() / 2).copied().unwrap_or(0.0);
        println!(
            "| {} | {} | {} | {:.0} | {} / {} |",
            task.name(),
            cells[0],
            cells[1],
            med,
            failed[0],
            failed[1]
        );
    }
}
