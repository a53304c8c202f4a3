//! Developer tasks. `cargo xtask bench render` measures the rasterizer; results go to BENCHMARKS.md.

use anyhow::{bail, Result};
use clap::{Parser, Subcommand};
use sim::env::SceneAssets;
use sim::render::{CameraPose, CameraSpec};
use sim::rng::Rng;
use sim::scene::apartment::{split_scene, Split};
use std::time::Instant;

mod train_step;

#[derive(Parser)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// The paper's Table III on our val set: trains every config in configs/table3 (resumable)
    /// with the release `uvonav`, evaluates each with eval-vo and prints a markdown table.
    Table3 {
        /// Test-time refinement iterations passed to eval-vo (0: the networks alone).
        #[arg(long, default_value_t = 0)]
        refine: usize,
    },
    /// Benchmarks: `render`, `conv2d`, `train-step`, `lstm`.
    Bench {
        name: String,
        /// train-step: frame size (square).
        #[arg(long, default_value_t = 64)]
        res: usize,
        /// train-step: ResNet18 base width.
        #[arg(long, default_value_t = 32)]
        width: usize,
        /// train-step: triples per step.
        #[arg(long, default_value_t = 16)]
        batch: usize,
        /// train-step: use plain candle ops instead of the fast kernels.
        #[arg(long)]
        plain: bool,
        /// Scene of the render benchmark.
        #[arg(long, default_value = "val/0")]
        scene: String,
        /// Seconds per resolution.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        /// Also print where one thread's time goes (render: scan conversion vs shading;
        /// train-step: every convolution shape on its own row).
        #[arg(long)]
        detail: bool,
        /// train-step: also score the unwarped sources (auto-masking, as the paper's loss; off in
        /// `configs/cpu.toml` and in the peer `torch_reference.py`).
        #[arg(long)]
        automask: bool,
        /// train-step: the fast convolution's layout: auto, per-image, batched, pairs or taps.
        #[arg(long, default_value = "auto")]
        conv: String,
        /// lstm: hidden size (the AIM's is 256).
        #[arg(long, default_value_t = 256)]
        hidden: usize,
        /// lstm: steps unrolled before one backward.
        #[arg(long, default_value_t = 64)]
        unroll: usize,
    },
}

fn main() -> Result<()> {
    // Before any thread starts: candle reads this when its thread pool starts.
    uvonav::ops::tune_candle_threads();
    uvonav::ops::tune_allocator();
    let cmd = Cli::parse().cmd;
    // The whole command on a worker of the kernels' thread pool (see `uvonav::ops::on_pool`),
    // as `uvonav` runs its commands, so the benchmarks time the same execution.
    uvonav::ops::on_pool(move || run(cmd))
}

fn run(cmd: Cmd) -> Result<()> {
    match cmd {
        Cmd::Table3 { refine } => table3(refine),
        Cmd::Bench {
            name,
            res,
            width,
            batch,
            plain,
            scene,
            seconds,
            detail,
            automask,
            conv,
            hidden,
            unroll,
        } => match name.as_str() {
            "render" => bench_render(&scene, seconds, detail),
            "conv2d" => bench_conv2d(seconds),
            "lstm" => bench_lstm(batch, hidden, unroll, seconds),
            "train-step" => {
                uvonav::ops::set_conv_strategy(match conv.as_str() {
                    "auto" => uvonav::ops::ConvStrategy::Auto,
                    "per-image" => uvonav::ops::ConvStrategy::PerImage,
                    "batched" => uvonav::ops::ConvStrategy::Batched,
                    "pairs" => uvonav::ops::ConvStrategy::Pairs,
                    "taps" => uvonav::ops::ConvStrategy::Taps,
                    other => {
                        bail!("--conv: '{other}' (known: auto, per-image, batched, pairs, taps)")
                    }
                });
                train_step::bench(res, width, batch, plain, seconds, detail, automask)
            }
            other => bail!("unknown benchmark '{other}' (known: render, conv2d, train-step, lstm)"),
        },
    }
}

/// RGB-D frames per second over random navigable poses of a scene, rendered in batches of 64
/// (as the batched environment does) on all cores.
fn bench_render(scene: &str, seconds: f64, detail: bool) -> Result<()> {
    let (split, index) = scene
        .split_once('/')
        .ok_or_else(|| anyhow::anyhow!("--scene: expected split/index"))?;
    let s = split_scene(Split::parse(split)?, index.parse()?)?;
    let assets = SceneAssets::new(s, Default::default(), Default::default())?;
    println!(
        "scene {scene}: {} triangles, {} textures, {} threads",
        assets.renderer.triangle_count(),
        assets.scene.textures.len(),
        rayon::current_num_threads()
    );
    let mut rng = Rng::new(1);
    let batch = 64;
    for (w, h) in [(128, 128), (256, 256), (341, 192)] {
        let cam = CameraSpec::new(w, h);
        let poses: Vec<CameraPose> = (0..batch * 16)
            .map(|_| {
                let p = assets
                    .grid
                    .sample_navigable(&mut rng)
                    .expect("navigable cell");
                let yaw = rng.range(0.0, std::f64::consts::TAU) as f32;
                cam.pose_of(&sim::agent::AgentState::new(p, yaw))
            })
            .collect();
        let mut rgb = vec![0u8; batch * w * h * 3];
        let mut depth = vec![0f32; batch * w * h];
        assets
            .renderer
            .render_batch(&cam, &poses[..batch], &mut rgb, &mut depth); // warm-up
        let t = Instant::now();
        let mut frames = 0;
        let mut k = 0;
        while t.elapsed().as_secs_f64() < seconds {
            let b = &poses[(k % 16) * batch..][..batch];
            assets.renderer.render_batch(&cam, b, &mut rgb, &mut depth);
            frames += batch;
            k += 1;
        }
        println!(
            "render {w}x{h} rgbd: {:.0} frames/s",
            frames as f64 / t.elapsed().as_secs_f64()
        );
        if !detail {
            continue;
        }
        // Where the time goes, on one thread: scan conversion vs shading.
        let mut scratch = sim::render::raster::Scratch::default();
        let (mut t_raster, mut t_shade) = (0.0, 0.0);
        let mut cover = 0usize;
        for p in &poses {
            let t0 = Instant::now();
            sim::render::raster::rasterize(&assets.renderer, &cam, p, &mut scratch);
            let t1 = Instant::now();
            sim::render::shade::shade(
                &assets.renderer,
                &cam,
                &scratch,
                &mut rgb[..w * h * 3],
                &mut depth[..w * h],
            );
            t_shade += t1.elapsed().as_secs_f64();
            t_raster += (t1 - t0).as_secs_f64();
            cover += scratch.setups.len();
        }
        let n = poses.len() as f64;
        println!(
            "  one thread: raster {:.3} ms, shade {:.3} ms per frame ({:.0} ns/pixel), {:.0} visible triangles",
            1e3 * t_raster / n,
            1e3 * t_shade / n,
            1e9 * t_shade / n / (w * h) as f64,
            cover as f64 / n
        );
    }
    Ok(())
}

/// The training-speed issue's conv2d shape (16x64x32x32, 3x3, 64 -> 64, stride 1, pad 1): forward
/// and forward + backward, uvonav's fast path against plain candle, median of timed repeats.
fn bench_conv2d(seconds: f64) -> Result<()> {
    use candle_core::{Device, Tensor, Var};
    use uvonav::ops::{conv2d_fast, conv2d_plain};
    let dev = Device::Cpu;
    let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (16, 64, 32, 32), &dev)?)?;
    let w = Var::from_tensor(&Tensor::randn(0f32, 0.05, (64, 64, 3, 3), &dev)?)?;
    let flops = 2.0 * 16.0 * 64.0 * 32.0 * 32.0 * 64.0 * 9.0;
    type Conv = fn(&Tensor, &Tensor, usize, usize) -> candle_core::Result<Tensor>;
    let time = |f: &dyn Fn() -> Result<()>| -> Result<f64> {
        f()?; // warm-up
        let mut v = Vec::new();
        let t0 = Instant::now();
        while v.len() < 3 || (t0.elapsed().as_secs_f64() < seconds && v.len() < 50) {
            let t = Instant::now();
            f()?;
            v.push(t.elapsed().as_secs_f64());
        }
        v.sort_by(|a, b| a.total_cmp(b));
        Ok(v[v.len() / 2])
    };
    let mut rows = Vec::new();
    for (name, conv) in [
        ("plain candle", conv2d_plain as Conv),
        ("uvonav fast", conv2d_fast as Conv),
    ] {
        let fwd = time(&|| {
            conv(x.as_tensor(), w.as_tensor(), 1, 1)?;
            Ok(())
        })?;
        let both = time(&|| {
            let y = conv(x.as_tensor(), w.as_tensor(), 1, 1)?;
            y.sqr()?.sum_all()?.backward()?;
            Ok(())
        })?;
        println!(
            "conv2d 3x3 64->64 16x64x32x32 {name}: forward {:.1} ms ({:.1} GFLOP/s), forward+backward {:.1} ms",
            fwd * 1e3,
            flops / fwd / 1e9,
            both * 1e3
        );
        rows.push((fwd, both));
    }
    println!(
        "fast / plain speed-up: forward {:.2}x, forward+backward {:.2}x",
        rows[0].0 / rows[1].0,
        rows[0].1 / rows[1].1
    );
    Ok(())
}

/// The AIM's recurrence: an LSTM cell (input 48 = action and collision embeddings) unrolled over
/// `unroll` steps, then backward through all of them; plain candle against the fused cell.
/// `xtask/peers/lstm_torch.py` times the same in PyTorch (torch.nn.LSTMCell).
fn bench_lstm(batch: usize, hidden: usize, unroll: usize, seconds: f64) -> Result<()> {
    use candle_core::{Device, Tensor, Var};
    let dev = Device::Cpu;
    let input = 48;
    let xs: Vec<Tensor> = (0..unroll)
        .map(|_| Tensor::randn(0f32, 1.0, (batch, input), &dev))
        .collect::<candle_core::Result<_>>()?;
    let k = 1.0 / (hidden as f32).sqrt();
    let w_ih = Var::from_tensor(&Tensor::rand(-k, k, (4 * hidden, input), &dev)?)?;
    let w_hh = Var::from_tensor(&Tensor::rand(-k, k, (4 * hidden, hidden), &dev)?)?;
    let bias = Var::from_tensor(&Tensor::rand(-k, k, 4 * hidden, &dev)?)?;
    let step = || -> Result<()> {
        let mut h = Tensor::zeros((batch, hidden), candle_core::DType::F32, &dev)?;
        let mut c = h.clone();
        let mut loss: Option<Tensor> = None;
        for x in &xs {
            (h, c) = uvonav::ops::lstm_cell(
                x,
                (&h, &c),
                w_ih.as_tensor(),
                w_hh.as_tensor(),
                bias.as_tensor(),
            )?;
            let l = h.sqr()?.mean_all()?;
            loss = Some(match loss {
                None => l,
                Some(t) => (t + l)?,
            });
        }
        loss.expect("unroll >= 1").backward()?;
        Ok(())
    };
    // The same loss through the whole-sequence op: mean over (B, H) of h^2, summed over steps.
    let xs_all = Tensor::stack(&xs, 0)?;
    let sequence = || -> Result<()> {
        let h0 = Tensor::zeros((batch, hidden), candle_core::DType::F32, &dev)?;
        let (hs, _) = uvonav::ops::lstm_sequence(
            &xs_all,
            (&h0, &h0),
            w_ih.as_tensor(),
            w_hh.as_tensor(),
            bias.as_tensor(),
        )?;
        (hs.sqr()?.sum_all()? / (batch * hidden) as f64)?.backward()?;
        Ok(())
    };
    let mut rates = Vec::new();
    let cell_step: &dyn Fn() -> Result<()> = &step;
    for (name, fast, step) in [
        ("plain candle, cell per step", false, cell_step),
        ("uvonav fast, cell per step", true, cell_step),
        (
            "uvonav fast, whole sequence",
            true,
            &sequence as &dyn Fn() -> Result<()>,
        ),
    ] {
        uvonav::ops::set_fast_ops(fast);
        step()?; // warm-up
        let mut v = Vec::new();
        let t0 = Instant::now();
        while v.len() < 3 || (t0.elapsed().as_secs_f64() < seconds && v.len() < 200) {
            let t = Instant::now();
            step()?;
            v.push(t.elapsed().as_secs_f64());
        }
        v.sort_by(|a, b| a.total_cmp(b));
        let med = v[v.len() / 2];
        let per_s = (batch * unroll) as f64 / med;
        println!(
            "lstm batch={batch} hidden={hidden} unroll={unroll} {name}: {:.2} ms per unroll (forward+backward), {per_s:.0} cell-steps/s",
            med * 1e3
        );
        rates.push(per_s);
    }
    uvonav::ops::set_fast_ops(true);
    println!(
        "against plain candle: fast cell {:.2}x, whole sequence {:.2}x",
        rates[1] / rates[0],
        rates[2] / rates[0]
    );
    Ok(())
}

/// Runs `target/release/uvonav` with `args`, streaming its stderr; returns its stdout.
fn uvonav(args: &[&str]) -> Result<String> {
    let exe = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/release/uvonav");
    let out = std::process::Command::new(&exe)
        .args(args)
        .stderr(std::process::Stdio::inherit())
        .output()
        .map_err(|e| {
            anyhow::anyhow!(
                "running {} (build it with cargo build --release): {e}",
                exe.display()
            )
        })?;
    if !out.status.success() {
        bail!("uvonav {args:?} failed ({})", out.status);
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

fn table3(refine: usize) -> Result<()> {
    let mut cfgs: Vec<_> = std::fs::read_dir("configs/table3")?
        .map(|e| e.map(|e| e.path()))
        .collect::<std::io::Result<_>>()?;
    cfgs.sort();
    let mut rows = Vec::new();
    for c in &cfgs {
        let name = c.file_stem().unwrap().to_string_lossy().to_string();
        let c = c.to_string_lossy().to_string();
        uvonav(&["train-vo", "--config", &c, "--quiet"])?;
        let run = format!("runs/table3/{name}");
        let out = uvonav(&[
            "eval-vo",
            "--weights",
            &format!("{run}/model.safetensors"),
            "--out",
            &format!("{run}/eval"),
            "--refine",
            &refine.to_string(),
            "--quiet",
        ])?;
        let line = |prefix: &str| {
            out.lines()
                .find(|l| l.starts_with(prefix))
                .unwrap_or("")
                .to_string()
        };
        println!("{name}: {}", line("vo per-step MAE:"));
        rows.push((name, line("vo per-step MAE:"), line("vo per-step std:")));
    }
    println!("| config | per-step MAE | std |");
    println!("|---|---|---|");
    for (n, m, s) in rows {
        let strip = |l: &str, p: &str| l.trim_start_matches(p).trim().to_string();
        println!(
            "| {n} | {} | {} |",
            strip(&m, "vo per-step MAE:"),
            strip(&s, "vo per-step std:")
        );
    }
    Ok(())
}
