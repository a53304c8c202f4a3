//! The VO dataset's on-disk format: a manifest (JSON) and chunk files laid out so that a reader can
//! memory-map them or read any frame with one positioned read. Poses live in separate files.
//!
//! Chunk file (`chunk-NNNNN.uvd`), little-endian, every block starting on a 64-byte boundary:
//! ```text
//! header   64 B   magic "UVOVOD01", u32 version, u32 width, u32 height, u32 frames,
//!                 u32 depth_scale (units per metre: 1000 = millimetres), zero padding
//! frames   8 B each: u32 trajectory id, u16 index in trajectory, u8 action (255 = first frame),
//!                 u8 collision flag of the step that led here
//! rgb      frames * height * width * 3 u8, row-major, interleaved RGB
//! depth    frames * height * width u16 z-depth in 1/depth_scale metres (0 = no reading)
//! ```
//! Pose file (`poses-NNNNN.bin`): per frame f32 x, y, z, yaw_rad (habitat world frame). Only
//! evaluation and labelled baselines read it; unsupervised training never opens it.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

pub const MAGIC: &[u8; 8] = b"UVOVOD01";
pub const VERSION: u32 = 1;
pub const HEADER_BYTES: usize = 64;
pub const DEPTH_SCALE: u32 = 1000;
/// Action code of a trajectory's first frame, which no step led to.
pub const NO_ACTION: u8 = 255;

/// Per-frame record of the frame table.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameInfo {
    pub trajectory: u32,
    pub index: u16,
    /// The action that led to this frame (habitat ids), or [`NO_ACTION`].
    pub action: u8,
    /// Whether that step collided.
    pub collided: bool,
}

/// A true pose of the pose files (evaluation only).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoseRecord {
    pub position: [f32; 3],
    pub yaw_rad: f32,
}

fn align64(n: usize) -> usize {
    n.div_ceil(64) * 64
}

/// Byte offsets of the blocks of a chunk with `frames` frames of `w x h`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Layout {
    pub width: usize,
    pub height: usize,
    pub frames: usize,
    pub table: usize,
    pub rgb: usize,
    pub depth: usize,
    pub total: usize,
}

impl Layout {
    pub fn new(width: usize, height: usize, frames: usize) -> Self {
        let table = HEADER_BYTES;
        let rgb = align64(table + 8 * frames);
        let depth = align64(rgb + frames * width * height * 3);
        let total = depth + frames * width * height * 2;
        Self {
            width,
            height,
            frames,
            table,
            rgb,
            depth,
            total,
        }
    }
}

/// Serialises one chunk into memory (the caller checksums and writes it).
pub fn encode_chunk(
    w: usize,
    h: usize,
    frames: &[FrameInfo],
    rgb: &[u8],
    depth_m: &[f32],
) -> Vec<u8> {
    assert_eq!(rgb.len(), frames.len() * w * h * 3);
    assert_eq!(depth_m.len(), frames.len() * w * h);
    build_chunk(w, h, frames, |out_rgb, out_depth| {
        out_rgb.copy_from_slice(rgb);
        out_depth.copy_from_slice(depth_m);
    })
}

/// Builds a chunk whose images `fill` writes: the RGB block in place in the chunk (frame after
/// frame, so a renderer writes it with no extra copy) and the depth in metres, which is then
/// quantised to the depth block.
pub fn build_chunk(
    w: usize,
    h: usize,
    frames: &[FrameInfo],
    fill: impl FnOnce(&mut [u8], &mut [f32]),
) -> Vec<u8> {
    let n = frames.len();
    let l = Layout::new(w, h, n);
    let mut out = vec![0u8; l.total];
    out[..8].copy_from_slice(MAGIC);
    for (i, v) in [VERSION, w as u32, h as u32, n as u32, DEPTH_SCALE]
        .iter()
        .enumerate()
    {
        out[8 + 4 * i..12 + 4 * i].copy_from_slice(&v.to_le_bytes());
    }
    for (i, f) in frames.iter().enumerate() {
        let o = l.table + 8 * i;
        out[o..o + 4].copy_from_slice(&f.trajectory.to_le_bytes());
        out[o + 4..o + 6].copy_from_slice(&f.index.to_le_bytes());
        out[o + 6] = f.action;
        out[o + 7] = f.collided as u8;
    }
    let mut depth_m = vec![0f32; n * w * h];
    fill(&mut out[l.rgb..l.rgb + n * w * h * 3], &mut depth_m);
    for (dst, d) in out[l.depth..].chunks_exact_mut(2).zip(&depth_m) {
        let mm = (d * DEPTH_SCALE as f32).round().clamp(0.0, u16::MAX as f32) as u16;
        dst.copy_from_slice(&mm.to_le_bytes());
    }
    out
}

pub fn encode_poses(poses: &[PoseRecord]) -> Vec<u8> {
    poses
        .iter()
        .flat_map(|p| [p.position[0], p.position[1], p.position[2], p.yaw_rad])
        .flat_map(f32::to_le_bytes)
        .collect()
}

/// Writes `bytes` to `path` atomically (a temporary file renamed into place), so that a killed run
/// never leaves a half-written chunk under the final name.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    let mut f = File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    f.write_all(bytes)
        .with_context(|| format!("writing {}", tmp.display()))?;
    f.sync_all().ok();
    std::fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
}

pub fn crc32(bytes: &[u8]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    h.update(bytes);
    h.finalize()
}

/// One chunk as the manifest lists it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChunkEntry {
    pub file: String,
    pub poses_file: String,
    pub frames: usize,
    /// Steps (actions) recorded in the chunk: frames minus trajectories.
    pub steps: usize,
    pub trajectories: usize,
    pub crc32: u32,
    pub poses_crc32: u32,
}

/// A parsed chunk, kept in memory (a reader may memory-map the same layout instead).
pub struct Chunk {
    pub path: PathBuf,
    pub layout: Layout,
    pub frames: Vec<FrameInfo>,
    bytes: Vec<u8>,
}

/// Parses and checks a chunk header; `file_len` is the chunk's size in bytes.
fn parse_header(head: &[u8], file_len: usize, path: &Path) -> Result<Layout> {
    let ctx = |m: String| anyhow::anyhow!("dataset chunk {}: {m}", path.display());
    if head.len() < HEADER_BYTES || &head[..8] != MAGIC {
        return Err(ctx(format!(
            "not a uvonav chunk (bad magic or {file_len} bytes)"
        )));
    }
    let word =
        |i: usize| u32::from_le_bytes(head[8 + 4 * i..12 + 4 * i].try_into().unwrap()) as usize;
    let (version, w, h, n, scale) = (word(0) as u32, word(1), word(2), word(3), word(4) as u32);
    if version != VERSION || scale != DEPTH_SCALE {
        return Err(ctx(format!(
            "version {version} / depth scale {scale}, expected {VERSION} / {DEPTH_SCALE}"
        )));
    }
    if w == 0 || h == 0 || w > 8192 || h > 8192 || n > 10_000_000 {
        return Err(ctx(format!("implausible header: {w}x{h}, {n} frames")));
    }
    let layout = Layout::new(w, h, n);
    if file_len != layout.total {
        return Err(ctx(format!(
            "truncated or padded: {file_len} bytes, the header implies {}",
            layout.total
        )));
    }
    Ok(layout)
}

fn parse_table(bytes: &[u8], layout: &Layout) -> Vec<FrameInfo> {
    (0..layout.frames)
        .map(|i| {
            let o = layout.table + 8 * i;
            FrameInfo {
                trajectory: u32::from_le_bytes(bytes[o..o + 4].try_into().unwrap()),
                index: u16::from_le_bytes(bytes[o + 4..o + 6].try_into().unwrap()),
                action: bytes[o + 6],
                collided: bytes[o + 7] != 0,
            }
        })
        .collect()
}

/// Reads only the header and frame table of a chunk (a few kB instead of the images).
pub fn read_frame_table(path: &Path) -> Result<(Layout, Vec<FrameInfo>)> {
    use std::io::Read;
    let mut f =
        File::open(path).with_context(|| format!("reading dataset chunk {}", path.display()))?;
    let len = f
        .metadata()
        .with_context(|| format!("reading dataset chunk {}", path.display()))?
        .len() as usize;
    let mut head = vec![0u8; HEADER_BYTES.min(len)];
    f.read_exact(&mut head)
        .with_context(|| format!("reading dataset chunk {}", path.display()))?;
    let layout = parse_header(&head, len, path)?;
    let mut bytes = head;
    bytes.resize(layout.rgb, 0);
    f.read_exact(&mut bytes[HEADER_BYTES..])
        .with_context(|| format!("reading dataset chunk {}", path.display()))?;
    let frames = parse_table(&bytes, &layout);
    Ok((layout, frames))
}

impl Chunk {
    /// Reads and validates a chunk; `expect_crc` (from the manifest) is checked when given.
    pub fn read(path: &Path, expect_crc: Option<u32>) -> Result<Chunk> {
        let bytes = std::fs::read(path)
            .with_context(|| format!("reading dataset chunk {}", path.display()))?;
        let layout = parse_header(&bytes, bytes.len(), path)?;
        if let Some(c) = expect_crc {
            let got = crc32(&bytes);
            if got != c {
                anyhow::bail!(
                    "dataset chunk {}: checksum {got:08x} differs from the manifest's {c:08x}",
                    path.display()
                );
            }
        }
        let frames = parse_table(&bytes, &layout);
        Ok(Chunk {
            path: path.to_owned(),
            layout,
            frames,
            bytes,
        })
    }

    /// RGB of frame `i`: `h * w * 3` bytes.
    pub fn rgb(&self, i: usize) -> &[u8] {
        let n = self.layout.width * self.layout.height * 3;
        &self.bytes[self.layout.rgb + i * n..][..n]
    }

    /// Depth of frame `i` as stored: 1/DEPTH_SCALE metres (0 = no reading).
    pub fn depth_mm(&self, i: usize) -> Vec<u16> {
        let n = self.layout.width * self.layout.height;
        self.bytes[self.layout.depth + 2 * i * n..][..2 * n]
            .chunks_exact(2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]))
            .collect()
    }

    /// Depth of frame `i` in metres.
    pub fn depth_m(&self, i: usize) -> Vec<f32> {
        let n = self.layout.width * self.layout.height;
        self.bytes[self.layout.depth + 2 * i * n..][..2 * n]
            .chunks_exact(2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]) as f32 / DEPTH_SCALE as f32)
            .collect()
    }
}

/// Reads a pose file (evaluation only).
pub fn read_poses(path: &Path, frames: usize) -> Result<Vec<PoseRecord>> {
    let bytes =
        std::fs::read(path).with_context(|| format!("reading pose file {}", path.display()))?;
    if bytes.len() != frames * 16 {
        bail!(
            "pose file {}: {} bytes, expected {} for {frames} frames",
            path.display(),
            bytes.len(),
            frames * 16
        );
    }
    let f: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    let poses: Vec<PoseRecord> = f
        .chunks_exact(4)
        .map(|p| PoseRecord {
            position: [p[0], p[1], p[2]],
            yaw_rad: p[3],
        })
        .collect();
    if let Some(i) = poses
        .iter()
        .position(|p| !p.position.iter().all(|v| v.is_finite()) || !p.yaw_rad.is_finite())
    {
        bail!(
            "pose file {}: frame {i} has a non-finite pose",
            path.display()
        );
    }
    Ok(poses)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunk_round_trip_and_truncation_is_reported() {
        let (w, h) = (5, 3);
        let frames = vec![
            FrameInfo {
                trajectory: 7,
                index: 0,
                action: NO_ACTION,
                collided: false,
            },
            FrameInfo {
                trajectory: 7,
                index: 1,
                action: 1,
                collided: true,
            },
        ];
        let rgb: Vec<u8> = (0..2 * w * h * 3).map(|i| i as u8).collect();
        let depth: Vec<f32> = (0..2 * w * h).map(|i| i as f32 * 0.25).collect();
        let bytes = encode_chunk(w, h, &frames, &rgb, &depth);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("chunk-00000.uvd");
        write_atomic(&p, &bytes).unwrap();
        let c = Chunk::read(&p, Some(crc32(&bytes))).unwrap();
        assert_eq!(c.frames, frames);
        assert_eq!(c.rgb(1), &rgb[w * h * 3..]);
        assert_eq!(c.depth_m(1), depth[w * h..].to_vec());
        std::fs::write(&p, &bytes[..bytes.len() - 10]).unwrap();
        let e = format!("{:#}", Chunk::read(&p, None).err().unwrap());
        assert!(
            e.contains("chunk-00000.uvd") && e.contains("truncated"),
            "{e}"
        );
        std::fs::write(&p, &bytes).unwrap();
        let e = format!(
            "{:#}",
            Chunk::read(&p, Some(crc32(&bytes) ^ 1)).err().unwrap()
        );
        assert!(e.contains("checksum"), "{e}");
    }
}
