//! Teacher motions for self-distillation (no labels): every step (f-1 -> f) of a training
//! dataset labelled with the test-time refinement (`vo::refine`, multi-start, on the loss's cues)
//! seeded by an unsupervised network. Neither the teacher nor the student ever reads a pose
//! file: the labels are the photometric alignment's own optimum, which is sharper than what the
//! network regresses from the same loss (on val, 1.0 cm against 6.5 cm per step).
//!
//! File format: a CSV `frame,dx,dz,dyaw` (the motion into `frame`, in frame-1's frame, metres and
//! radians) after `#` lines naming its provenance. Written in chunks, so a killed run resumes.

use super::config::VoConfig;
use super::data::VoData;
use super::eval::{predict_pairs, refine_pairs, trajectories};
use super::net::CpNet;
use crate::progress::Progress;
use anyhow::{bail, Context, Result};
use std::io::Write;
use std::path::Path;

/// Motions per frame index (None for a trajectory's first frame).
pub type TeacherMotions = Vec<Option<[f32; 3]>>;

const HEADER: &str = "frame,dx,dz,dyaw";
/// Pairs labelled between two appends to the file.
const CHUNK: usize = 512;

/// Reads a teacher file for a dataset of `frames` frames.
pub fn load_teacher(path: &Path, frames: usize) -> Result<TeacherMotions> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading teacher motions {}", path.display()))?;
    parse(&text, frames).with_context(|| format!("parsing teacher motions {}", path.display()))
}

fn parse(text: &str, frames: usize) -> Result<TeacherMotions> {
    let mut out = vec![None; frames];
    let mut seen_header = false;
    for (no, line) in text.lines().enumerate() {
        if line.starts_with('#') || line.trim().is_empty() {
            continue;
        }
        if !seen_header {
            if line.trim() != HEADER {
                bail!("line {}: expected the header `{HEADER}`", no + 1);
            }
            seen_header = true;
            continue;
        }
        let f: Vec<&str> = line.split(',').collect();
        // A line cut by a kill is the last one; it is dropped and labelled again.
        if f.len() != 4 {
            continue;
        }
        let frame: usize = f[0]
            .parse()
            .with_context(|| format!("line {}: frame `{}`", no + 1, f[0]))?;
        if frame == 0 || frame >= frames {
            bail!(
                "line {}: frame {frame} outside the dataset (1..{frames})",
                no + 1
            );
        }
        let mut m = [0f32; 3];
        let mut ok = true;
        for (v, s) in m.iter_mut().zip(&f[1..]) {
            match s.trim().parse::<f32>() {
                Ok(x) if x.is_finite() => *v = x,
                _ => ok = false,
            }
        }
        if ok {
            out[frame] = Some(m);
        }
    }
    if !seen_header {
        bail!("no `{HEADER}` header");
    }
    Ok(out)
}

/// Labels every step of `data` that `path` does not hold yet and appends it there; returns the
/// number of steps labelled in all. `net` (with `cfg`, its run's config) seeds the refinement.
pub fn label_dataset(
    net: &CpNet,
    cfg: &VoConfig,
    data: &VoData,
    refine_iters: usize,
    provenance: &str,
    path: &Path,
    quiet: bool,
) -> Result<usize> {
    anyhow::ensure!(refine_iters > 0, "the teacher needs refinement iterations");
    let frames = data.frames.len();
    let done = if path.exists() {
        load_teacher(path, frames)?
    } else {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        std::fs::write(path, format!("# {provenance}\n{HEADER}\n"))
            .with_context(|| format!("writing {}", path.display()))?;
        vec![None; frames]
    };
    let pairs: Vec<(usize, usize)> = trajectories(data)
        .into_iter()
        .flat_map(|r| (r.start..r.end - 1).map(|i| (i, i + 1)))
        .collect();
    let todo: Vec<(usize, usize)> = pairs
        .iter()
        .copied()
        .filter(|&(_, b)| done[b].is_none())
        .collect();
    let mut file = std::fs::OpenOptions::new().append(true).open(path)?;
    // A line a kill cut short must not run into the next one.
    if !std::fs::read(path)?.ends_with(b"\n") {
        writeln!(file)?;
    }
    let mut progress = Progress::resumed("steps", pairs.len(), pairs.len() - todo.len());
    let mut labelled = pairs.len() - todo.len();
    for chunk in todo.chunks(CHUNK) {
        let (init, _) = predict_pairs(net, data, chunk, 64, cfg.loss.edge_sigma)?;
        let refined = refine_pairs(data, chunk, &init, refine_iters, &cfg.loss, &cfg.model.bins);
        let mut text = String::new();
        for (&(_, b), m) in chunk.iter().zip(&refined) {
            text.push_str(&format!("{b},{:.6},{:.6},{:.6}\n", m[0], m[1], m[2]));
        }
        file.write_all(text.as_bytes())?;
        file.flush()?;
        labelled += chunk.len();
        if !quiet {
            progress.update(labelled);
        }
    }
    if !quiet {
        progress.finish(labelled);
    }
    Ok(labelled)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_drops_a_cut_last_line() {
        let t = "# provenance\nframe,dx,dz,dyaw\n1,0.01,-0.25,0.0\n3,0,0,0.17\n4,0.0";
        let m = parse(t, 5).unwrap();
        assert_eq!(m[1], Some([0.01, -0.25, 0.0]));
        assert_eq!(m[3], Some([0.0, 0.0, 0.17]));
        assert_eq!(m[4], None);
        assert_eq!(m[0], None);
    }

    #[test]
    fn rejects_bad_files() {
        assert!(parse("1,0,0,0\n", 5).is_err(), "no header");
        assert!(
            parse("frame,dx,dz,dyaw\n9,0,0,0\n", 5).is_err(),
            "frame out of range"
        );
        assert!(
            parse("frame,dx,dz,dyaw\nx,0,0,0\n", 5).is_err(),
            "bad frame"
        );
    }
}
