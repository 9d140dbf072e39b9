//! Train-step and inference benchmark of the policy (not a test): parameter counts, train-step
//! ms/step and samples/s for tiny/small/base at stated micro-batch sizes, inference ms per
//! action chunk (subtask decode from the KV cache + 10 Euler steps, prefix once), and faer GEMM
//! GFLOP/s at the model's own shapes beside the FMA peak of the CPU it runs on (its vector
//! width read from /proc/cpuinfo: AVX-512 or AVX2). Train step and inference run in a rayon
//! pool of 1, then 2 threads (identical bits either way), with the speed-up printed. Where
//! `python3 -c "import torch"` works, the PyTorch peer (`benches/peers/vla_torch.py`, the same
//! architecture) runs the same step in the same run, and the ratios are printed.
//!
//! Run: `cargo bench -p joyra-model --bench train_step` (add `-- quick` for fewer repeats,
//! `-- gemm` for the GEMM table only, `-- infer` for the `small` inference figures only,
//! `-- no-peer` to skip PyTorch).

#[path = "../tests/common/mod.rs"]
mod common;

use joyra_model::action_space::ACTION_DIM;
use joyra_model::backend::{Backend, CpuBackend, View, ViewMut};
use joyra_model::config::ModelConfig;
use joyra_model::loss::StageLoss;
use joyra_model::optim::{AdamW, AdamWConfig};
use joyra_model::vla::Vla;
use std::process::Command;
use std::time::Instant;

/// What /proc/cpuinfo says about the vector units and the clock.
struct Cpu {
    model: String,
    avx512: bool,
    avx2_fma: bool,
    ghz: f64,
}

impl Cpu {
    fn detect() -> Self {
        let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let field = |key: &str| {
            info.lines()
                .find(|l| l.starts_with(key))
                .and_then(|l| l.split(':').nth(1))
                .map(|v| v.trim().to_string())
                .unwrap_or_default()
        };
        let flags = field("flags");
        let has = |f: &str| flags.split_whitespace().any(|x| x == f);
        Cpu {
            model: field("model name"),
            avx512: has("avx512f"),
            avx2_fma: has("avx2") && has("fma"),
            ghz: field("cpu MHz").parse::<f64>().unwrap_or(0.0) / 1e3,
        }
    }
    /// f32 flops per cycle and core: two FMA units of 16 (AVX-512) or 8 (AVX2) lanes.
    fn flops_per_cycle(&self) -> f64 {
        if self.avx512 {
            64.0
        } else if self.avx2_fma {
            32.0
        } else {
            16.0
        }
    }
    fn width(&self) -> &'static str {
        if self.avx512 {
            "AVX-512"
        } else if self.avx2_fma {
            "AVX2+FMA"
        } else {
            "SSE"
        }
    }
    fn peak_gflops(&self) -> f64 {
        self.flops_per_cycle() * self.ghz
    }
}

/// The PyTorch peer's script, if its Python has torch.
fn peer_script() -> Option<std::path::PathBuf> {
    let script =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../benches/peers/vla_torch.py");
    let ok = Command::new("python3")
        .args(["-c", "import torch"])
        .output()
        .is_ok_and(|o| o.status.success());
    (ok && script.exists()).then_some(script)
}

/// The peer's median ms per step for `config` at `threads`, with the bench's mean token counts.
fn peer_ms(
    script: &std::path::Path,
    config: &str,
    batch: usize,
    threads: usize,
    reps: usize,
    tokens: [usize; 3],
) -> Option<f64> {
    let out = Command::new("python3")
        .arg(script)
        .args(["--config", config])
        .args(["--batch", &batch.to_string()])
        .args(["--threads", &threads.to_string()])
        .args(["--reps", &reps.to_string()])
        .args(["--prefix-tokens", &tokens[0].to_string()])
        .args(["--target-tokens", &tokens[1].to_string()])
        .args(["--visible-targets", &tokens[2].to_string()])
        .output()
        .ok()?;
    let text = String::from_utf8_lossy(&out.stdout);
    let v: serde_json::Value = serde_json::from_str(text.lines().last()?).ok()?;
    v.get("ms_per_step")?.as_f64()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).expect("finite timings"));
    v[v.len() / 2]
}

fn gemm_gflops(m: usize, k: usize, n: usize, reps: usize) -> f64 {
    let be = CpuBackend::default();
    let a: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 * 0.1).collect();
    let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
    let mut c = vec![0.0; m * n];
    let mut t = Vec::new();
    for _ in 0..reps {
        let s = Instant::now();
        be.gemm(
            ViewMut::new(&mut c, m, n),
            View::new(&a, m, k),
            View::new(&b, k, n),
            1.0,
            false,
        );
        t.push(s.elapsed().as_secs_f64());
    }
    2.0 * (m * k * n) as f64 / median(t) / 1e9
}

/// Matrix-product FLOPs (2 per multiply-add) of one inferred chunk: the prefix pass over
/// `n` rows, `gen` decoded tokens, the context projection and `flow_steps` expert passes. The
/// element-wise work (norms, activations, softmax) is left out: it is O(rows·width).
fn chunk_flops(c: &ModelConfig, n: usize, gen: usize) -> f64 {
    let (d, ff, de, eff) = (
        c.backbone.d_model,
        c.backbone.d_ff,
        c.expert.d_model,
        c.expert.d_ff,
    );
    let mut macs = c.image_tokens() * c.patch_dim() * d + d * c.backbone.vocab_size;
    macs += c.backbone.n_layers * (4 * n * d * d + 2 * n * d * ff + 2 * n * n * d);
    for t in 0..gen {
        let ctx = n + t + 1;
        macs += c.backbone.n_layers * (4 * d * d + 2 * d * ff + 2 * ctx * d)
            + d * c.backbone.vocab_size;
    }
    let nz = n + gen;
    macs += nz * d * de;
    let (h, l) = (
        c.flow.horizon,
        1 + c.expert.n_future_tokens + c.flow.horizon,
    );
    let nkv = l + nz;
    let per_step = c.expert.time_embed_dim * de
        + 2 * de * de
        + ACTION_DIM * de
        + h * ACTION_DIM * de
        + h * de * de
        + c.expert.layers
            * (2 * de * de
                + 2 * l * de * de
                + 2 * nkv * de * de
                + 2 * l * nkv * de
                + 2 * l * de * eff)
        + h * de * ACTION_DIM;
    macs += c.flow.steps * per_step;
    2.0 * macs as f64
}

fn pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("a rayon pool builds")
}

fn main() {
    let quick = std::env::args().any(|a| a == "quick");
    let cpu = Cpu::detect();
    println!("joyra-model train_step bench (backend cpu-faer: Par::Seq pieces; 1 and 2 rayon threads in the same run)");
    println!(
        "CPU: {} | {} | {:.2} GHz (cpuinfo) | FMA peak {:.0} flops/cycle ≈ {:.0} GF/s per core (boost clocks go above it)",
        cpu.model,
        cpu.width(),
        cpu.ghz,
        cpu.flops_per_cycle(),
        cpu.peak_gflops()
    );
    let peer = if std::env::args().any(|a| a == "no-peer") {
        None
    } else {
        peer_script()
    };
    match &peer {
        Some(p) => println!("peer: PyTorch, {} (same architecture, eager)", p.display()),
        None => println!("peer: none (python3 without torch, or `no-peer`)"),
    }
    let gemm_only = std::env::args().any(|a| a == "gemm");
    let infer_only = std::env::args().any(|a| a == "infer");
    let plans: [(&str, usize, usize); 3] = [("tiny", 8, 20), ("small", 8, 5), ("base", 2, 2)];
    for (name, batch, reps) in plans {
        if gemm_only {
            break;
        }
        if infer_only && name != "small" {
            continue;
        }
        let cfg = ModelConfig::named(name).expect("named config");
        let mut vla = Vla::new(cfg.clone(), 1).expect("valid");
        let ex: Vec<_> = (0..batch)
            .map(|i| common::example(&cfg, 10 + i as u64, 1))
            .collect();
        let seq = cfg.image_tokens()
            + ex.iter()
                .map(|e| e.prefix_tokens.len() + e.target_tokens.len())
                .sum::<usize>()
                / batch;
        let mut g = vec![0.0; vla.param_count()];
        let mut opt = AdamW::new(AdamWConfig::default(), vla.params().decay_mask());
        let stage = StageLoss::Stage2 { alpha: 1.0 };
        let reps = if quick { reps.min(3) } else { reps };
        let reps = if infer_only { 0 } else { reps };
        let mean = |f: &dyn Fn(&joyra_model::batch::Example) -> usize| {
            (ex.iter().map(f).sum::<usize>() as f64 / batch as f64).round() as usize
        };
        let tokens = [
            mean(&|e| e.prefix_tokens.len()),
            mean(&|e| e.target_tokens.len()),
            mean(&|e| e.expert_visible_targets),
        ];
        let mut train_ms = Vec::new();
        let mut peer_train = Vec::new();
        for threads in [1, 2] {
            if reps == 0 {
                break;
            }
            let t = pool(threads).install(|| {
                vla.loss_and_grad(&ex, &stage, 0, &mut g).expect("valid");
                let mut t = Vec::new();
                for s in 0..reps {
                    let st = Instant::now();
                    vla.loss_and_grad(&ex, &stage, s as u64, &mut g)
                        .expect("valid");
                    opt.step(vla.params_mut().flat_mut(), &g).expect("layout");
                    t.push(st.elapsed().as_secs_f64());
                }
                t
            });
            let ms = median(t) * 1e3;
            train_ms.push(ms);
            println!(
                "{name:>5}: {:>10} params | train step (stage 2, batch {batch}, ~{seq} backbone tokens/example), {threads} thread(s): {ms:8.1} ms/step, {:7.1} samples/s (median of {reps})",
                vla.param_count(),
                batch as f64 / ms * 1e3
            );
            if let Some(p) = peer.as_deref().filter(|_| name != "tiny") {
                if let Some(pm) = peer_ms(p, name, batch, threads, reps, tokens) {
                    peer_train.push(pm);
                    println!(
                        "{name:>5}: PyTorch peer, same step, {threads} thread(s): {pm:8.1} ms/step | joyra {:.2}× the peer's speed",
                        pm / ms
                    );
                }
            }
        }
        if let [one, two] = train_ms[..] {
            println!(
                "{name:>5}: train step 1→2 threads speed-up {:.2}×",
                one / two
            );
        }
        if let [one, two] = peer_train[..] {
            println!(
                "{name:>5}: PyTorch peer 1→2 threads speed-up {:.2}×",
                one / two
            );
        }
        let e = {
            let mut e = ex[0].clone();
            e.target_tokens.truncate(1);
            e.target_mask.truncate(1);
            e.expert_visible_targets = 1;
            e
        };
        let n_inf = if quick {
            3
        } else if infer_only {
            21
        } else {
            10
        };
        let n_rows = cfg.image_tokens() + e.prefix_tokens.len() + 1;
        let mut inf_ms = Vec::new();
        for threads in [1, 2] {
            let (ti, ntok) = pool(threads).install(|| {
                vla.infer(&e, 8, common::EOS, 0).expect("valid");
                let mut ti = Vec::new();
                let mut ntok = 0;
                for s in 0..n_inf {
                    let st = Instant::now();
                    let inf = vla.infer(&e, 8, common::EOS, s).expect("valid");
                    ti.push(st.elapsed().as_secs_f64());
                    ntok = inf.subtask_tokens.len();
                }
                (ti, ntok)
            });
            let ms = median(ti) * 1e3;
            inf_ms.push(ms);
            let gf = chunk_flops(&cfg, n_rows, ntok);
            println!(
                "{name:>5}: inference, {threads} thread(s): {ms:8.2} ms/chunk (prefix {n_rows} tokens once, {ntok} subtask tokens from the KV cache, {} Euler steps; median of {n_inf}) | {:.3} GFLOP/chunk in products, {:.1} GF/s",
                cfg.flow.steps,
                gf / 1e9,
                gf / 1e9 / (ms / 1e3)
            );
        }
        println!(
            "{name:>5}: inference 1→2 threads speed-up {:.2}×",
            inf_ms[0] / inf_ms[1]
        );
    }
    if infer_only {
        return;
    }
    let peak = cpu.peak_gflops();
    println!(
        "GEMM GFLOP/s at the model's shapes (faer, one call, 1-thread pool; {} peak ≈ {peak:.0} GF/s/core at {:.2} GHz):",
        cpu.width(),
        cpu.ghz
    );
    let shapes = [
        ("small qkv/o   [8·~140, 256]·[256, 256]", 1120, 256, 256),
        ("small mlp up  [8·~140, 256]·[256, 1024]", 1120, 256, 1024),
        ("small mlp dn  [8·~140, 1024]·[1024, 256]", 1120, 1024, 256),
        ("small expert  [8·25, 192]·[192, 768]", 200, 192, 768),
        ("infer z k/v   [~165, 192]·[192, 192]", 165, 192, 192),
        ("infer mlp up  [25, 192]·[192, 768]", 25, 192, 768),
        ("base qkv/o    [2·~200, 512]·[512, 512]", 400, 512, 512),
        ("base mlp up   [2·~200, 512]·[512, 2048]", 400, 512, 2048),
        ("attn scores   [140, 64]·[64, 140]", 140, 64, 140),
        ("peer: square  [256, 256]·[256, 256]", 256, 256, 256),
        ("peer: square  [512, 512]·[512, 512]", 512, 512, 512),
    ];
    for (label, m, k, n) in shapes {
        let reps = if quick { 5 } else { 20 };
        let gf = pool(1).install(|| gemm_gflops(m, k, n, reps));
        let gf2 = pool(2).install(|| gemm_gflops(m, k, n, reps));
        println!(
            "  {label:<44} {gf:7.1} GF/s ({:4.0}% of peak) | 2 threads {gf2:7.1} GF/s",
            gf / peak * 100.0
        );
    }
}
