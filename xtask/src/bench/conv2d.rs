//! `cargo xtask bench conv2d`: one convolution shape, uvonav's fast path against plain candle
//! (or, with `--conv`, the fast path in one layout only: how the `Auto` thresholds are measured).

use super::train_step::median;
use anyhow::{bail, Result};
use candle_core::{Device, Tensor, Var};
use std::time::Instant;
use uvonav::ops::{conv2d_fast, conv2d_plain, set_conv_strategy, ConvStrategy};

/// `cargo xtask bench conv2d`'s flags.
#[derive(clap::Args)]
pub struct Args {
    /// Seconds of timed repeats per pass (at least 3 repeats, at most 50).
    #[arg(long, default_value_t = 5.0)]
    seconds: f64,
    /// The shape N,C,H,W,O,K,S: N images of C x H x W, O output channels, a K x K kernel with
    /// stride S and padding K / 2. Default: the training-speed issue's 16,64,32,32,64,3,1.
    #[arg(long, default_value = "16,64,32,32,64,3,1", value_parser = parse_shape)]
    shape: [usize; 7],
    /// Time only the fast path, in these layouts (comma-separated: per-image, batched, pairs,
    /// taps, auto) instead of fast against plain candle.
    #[arg(long, value_delimiter = ',')]
    conv: Vec<ConvStrategy>,
}

fn parse_shape(s: &str) -> Result<[usize; 7], String> {
    let v: Vec<usize> = s
        .split(',')
        .map(|t| t.trim().parse().map_err(|e| format!("{t:?}: {e}")))
        .collect::<Result<_, _>>()?;
    let a: [usize; 7] = v
        .try_into()
        .map_err(|_| "expected seven numbers N,C,H,W,O,K,S".to_string())?;
    if a.contains(&0) {
        return Err("every number of the shape must be positive".into());
    }
    Ok(a)
}

/// Median seconds of `f` over timed repeats (after one warm-up call).
fn time(seconds: f64, f: &dyn Fn() -> Result<()>) -> Result<f64> {
    f()?;
    let mut v = Vec::new();
    let t0 = Instant::now();
    while v.len() < 3 || (t0.elapsed().as_secs_f64() < seconds && v.len() < 50) {
        let t = Instant::now();
        f()?;
        v.push(t.elapsed().as_secs_f64());
    }
    Ok(median(v))
}

/// Forward, and forward + backward, median of timed repeats, per variant of the shape.
pub fn run(a: &Args) -> Result<()> {
    let [n, c, h, w, o, k, s] = a.shape;
    let pad = k / 2;
    if h + 2 * pad < k || w + 2 * pad < k {
        bail!("a {k}x{k} kernel does not fit a {h}x{w} map padded by {pad}");
    }
    let dev = Device::Cpu;
    let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (n, c, h, w), &dev)?)?;
    let wt = Var::from_tensor(&Tensor::randn(0f32, 0.05, (o, c, k, k), &dev)?)?;
    let (oh, ow) = ((h + 2 * pad - k) / s + 1, (w + 2 * pad - k) / s + 1);
    // Nominal FLOPs: padded taps counted, as the op tables count them.
    let flops = 2.0 * (n * o * oh * ow * c * k * k) as f64;
    type Conv = fn(&Tensor, &Tensor, usize, usize) -> candle_core::Result<Tensor>;
    let variants: Vec<(String, Conv, ConvStrategy)> = if a.conv.is_empty() {
        vec![
            ("plain candle".into(), conv2d_plain, ConvStrategy::Auto),
            ("uvonav fast".into(), conv2d_fast, ConvStrategy::Auto),
        ]
    } else {
        a.conv
            .iter()
            .map(|&st| (format!("fast {st:?}"), conv2d_fast as Conv, st))
            .collect()
    };
    let label = format!("{n}x{c}x{h}x{w} * {o}x{c}x{k}x{k} /{s}");
    let mut rows = Vec::new();
    for (name, conv, st) in &variants {
        set_conv_strategy(*st);
        let fwd = time(a.seconds, &|| {
            conv(x.as_tensor(), wt.as_tensor(), s, pad)?;
            Ok(())
        })?;
        let both = time(a.seconds, &|| {
            let y = conv(x.as_tensor(), wt.as_tensor(), s, pad)?;
            y.sqr()?.sum_all()?.backward()?;
            Ok(())
        })?;
        print!(
            "conv2d {label} {name}: forward {:.2} ms ({:.1} GFLOP/s), forward+backward {:.2} ms ({:.1} GFLOP/s)",
            fwd * 1e3,
            flops / fwd / 1e9,
            both * 1e3,
            3.0 * flops / both / 1e9
        );
        if a.conv.is_empty() {
            println!();
        } else {
            // The gradients apart: an untracked input skips its gradient, so forward + the
            // weight's gradient alone, and the input's gradient is the rest.
            let xt = x.as_tensor().detach();
            let fw = time(a.seconds, &|| {
                let y = conv(&xt, wt.as_tensor(), s, pad)?;
                y.sqr()?.sum_all()?.backward()?;
                Ok(())
            })?;
            println!(
                "; grad w {:.2} ms, grad x {:.2} ms",
                (fw - fwd).max(0.0) * 1e3,
                (both - fw).max(0.0) * 1e3
            );
        }
        rows.push((fwd, both));
    }
    set_conv_strategy(ConvStrategy::Auto);
    if a.conv.is_empty() {
        println!(
            "fast / plain speed-up: forward {:.2}x, forward+backward {:.2}x",
            rows[0].0 / rows[1].0,
            rows[0].1 / rows[1].1
        );
    }
    Ok(())
}
