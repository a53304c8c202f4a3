//! glTF binary data access: header and index pre-checks, buffer/image URIs, and accessor decoding
//! with every offset bounds-checked, so malformed files give errors instead of panics in `gltf`.

use std::path::{Path, PathBuf};

use gltf::accessor::{DataType, Dimensions};
use gltf::{Accessor, Document};

use crate::SimError;

/// Largest element count accepted for an accessor without a buffer view (all zeros), so a
/// hostile `count` cannot make us allocate without bound.
const MAX_ZERO_FILL_COMPONENTS: usize = 1 << 26;

/// `gltf`'s GLB parser subtracts the header size from the declared length unchecked; reject
/// short or inconsistent headers here first.
pub(super) fn check_glb_header(bytes: &[u8]) -> Result<(), String> {
    if !bytes.starts_with(b"glTF") {
        return Ok(());
    }
    if bytes.len() < 20 {
        return Err(format!(
            "truncated GLB: {} bytes, a header needs at least 20",
            bytes.len()
        ));
    }
    let word = |i: usize| u32::from_le_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]]);
    if word(4) != 2 {
        return Err(format!("unsupported GLB version {} (expected 2)", word(4)));
    }
    let declared = word(8) as usize;
    if declared < 20 || declared > bytes.len() {
        return Err(format!(
            "truncated GLB: the header declares {declared} bytes, the file has {}",
            bytes.len()
        ));
    }
    Ok(())
}

/// gltf-json's validation indexes `accessors[POSITION]` without a bounds check; do it first.
pub(super) fn check_attribute_indices(root: &gltf::json::Root) -> Result<(), String> {
    for (mi, mesh) in root.meshes.iter().enumerate() {
        for (pi, prim) in mesh.primitives.iter().enumerate() {
            if let Some(a) = prim
                .attributes
                .values()
                .find(|a| a.value() >= root.accessors.len())
            {
                return Err(format!(
                    "malformed glTF: mesh {mi} primitive {pi} refers to accessor {} of {}",
                    a.value(),
                    root.accessors.len()
                ));
            }
        }
    }
    Ok(())
}

pub(super) fn load_buffers(
    doc: &Document,
    blob: Option<&[u8]>,
    path: &Path,
    base_dir: &Path,
) -> Result<Vec<Vec<u8>>, SimError> {
    let mut out = Vec::new();
    for buf in doc.buffers() {
        let data = match buf.source() {
            gltf::buffer::Source::Bin => blob.map(<[u8]>::to_vec).ok_or_else(|| {
                SimError::file(
                    path,
                    format!(
                        "buffer {} has no uri and there is no GLB binary chunk",
                        buf.index()
                    ),
                )
            })?,
            gltf::buffer::Source::Uri(uri) => match resolve_uri(uri, base_dir) {
                Ok(UriSource::Embedded(d)) => d,
                Ok(UriSource::File(p)) => std::fs::read(&p).map_err(|e| {
                    SimError::file(
                        &p,
                        format!(
                            "cannot read buffer {} referenced by {}: {e}",
                            buf.index(),
                            path.display()
                        ),
                    )
                })?,
                Err(m) => return Err(SimError::file(path, format!("buffer {}: {m}", buf.index()))),
            },
        };
        if data.len() < buf.length() {
            return Err(SimError::file(
                path,
                format!(
                    "truncated data: buffer {} declares {} bytes but has {}",
                    buf.index(),
                    buf.length(),
                    data.len()
                ),
            ));
        }
        out.push(data);
    }
    Ok(out)
}

/// Where a URI's bytes come from.
pub(super) enum UriSource {
    Embedded(Vec<u8>),
    File(PathBuf),
}

/// Resolves a glTF URI: base64 `data:` URIs are decoded, relative or `file:` URIs become
/// paths under `base_dir` (percent-decoded). Errors are plain messages for the caller to wrap.
pub(super) fn resolve_uri(uri: &str, base_dir: &Path) -> Result<UriSource, String> {
    if let Some(rest) = uri.strip_prefix("data:") {
        let (meta, payload) = rest
            .split_once(',')
            .ok_or_else(|| "a data URI without a ',' separator".to_string())?;
        if !meta.ends_with(";base64") {
            return Err("only base64 data URIs are supported".into());
        }
        return base64_decode(payload).map(UriSource::Embedded);
    }
    let rel = if let Some(p) = uri.strip_prefix("file://") {
        p
    } else if let Some(p) = uri.strip_prefix("file:") {
        p
    } else if uri.contains("://") {
        return Err(format!("unsupported URI scheme in '{uri}'"));
    } else {
        uri
    };
    let decoded = percent_decode(rel)?;
    Ok(UriSource::File(base_dir.join(decoded)))
}

/// Decodes standard base64 (RFC 4648 alphabet, optional '=' padding).
pub(super) fn base64_decode(text: &str) -> Result<Vec<u8>, String> {
    let digits = text.trim_end_matches('=').as_bytes();
    let mut out = Vec::with_capacity(digits.len() * 3 / 4);
    let mut acc: u32 = 0;
    let mut bits = 0;
    for (i, &c) in digits.iter().enumerate() {
        let v = match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' => 62,
            b'/' => 63,
            _ => return Err(format!("invalid base64 character at position {i}")),
        };
        acc = (acc << 6) | v as u32;
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
            acc &= (1 << bits) - 1;
        }
    }
    if digits.len() % 4 == 1 {
        return Err("truncated base64 data".into());
    }
    Ok(out)
}

/// Undoes %XX escapes in a relative URI; the result must be UTF-8.
fn percent_decode(text: &str) -> Result<String, String> {
    let b = text.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%' {
            let hex = b
                .get(i + 1..i + 3)
                .and_then(|h| std::str::from_utf8(h).ok());
            let byte = hex.and_then(|h| u8::from_str_radix(h, 16).ok());
            out.push(byte.ok_or_else(|| format!("bad %-escape in URI '{text}'"))?);
            i += 3;
        } else {
            out.push(b[i]);
            i += 1;
        }
    }
    String::from_utf8(out).map_err(|_| format!("URI '{text}' is not UTF-8 after %-decoding"))
}

/// The bytes of a buffer view, checked against its buffer.
pub(super) fn view_bytes<'b>(
    view: &gltf::buffer::View,
    buffers: &'b [Vec<u8>],
) -> Result<&'b [u8], String> {
    let data = buffers
        .get(view.buffer().index())
        .ok_or_else(|| format!("buffer view {} refers to a missing buffer", view.index()))?;
    let start = view.offset();
    let end = start.saturating_add(view.length());
    data.get(start..end).ok_or_else(|| {
        format!(
            "buffer view {} covers bytes {start}..{end} but buffer {} has only {} bytes",
            view.index(),
            view.buffer().index(),
            data.len()
        )
    })
}

/// Appends `count` elements of `dims` components each, read from `bytes` at `offset` with `stride`.
fn read_strided(
    bytes: &[u8],
    offset: usize,
    stride: usize,
    count: usize,
    ty: DataType,
    dims: usize,
    out: &mut Vec<f64>,
) -> Result<(), String> {
    if count == 0 {
        return Ok(());
    }
    let comp = ty.size();
    let elem = comp * dims;
    let end = (count - 1)
        .checked_mul(stride)
        .and_then(|s| s.checked_add(offset))
        .and_then(|s| s.checked_add(elem));
    match end {
        Some(end) if end <= bytes.len() => {}
        _ => {
            return Err(format!(
                "{count} elements of {elem} bytes (stride {stride}, offset {offset}) do not fit \
                 in a buffer view of {} bytes",
                bytes.len()
            ))
        }
    }
    out.reserve(count * dims);
    for i in 0..count {
        let base = offset + i * stride;
        for c in 0..dims {
            // In range: base + (c + 1) * comp <= end <= bytes.len() was checked above.
            let b = &bytes[base + c * comp..base + (c + 1) * comp];
            out.push(match ty {
                DataType::I8 => b[0] as i8 as f64,
                DataType::U8 => b[0] as f64,
                DataType::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
                DataType::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
                DataType::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                DataType::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            });
        }
    }
    Ok(())
}

/// Maps a normalized integer component to [0, 1] or [-1, 1] as the glTF spec defines.
fn normalize(v: f64, ty: DataType) -> f64 {
    match ty {
        DataType::I8 => (v / 127.0).max(-1.0),
        DataType::U8 => v / 255.0,
        DataType::I16 => (v / 32767.0).max(-1.0),
        DataType::U16 => v / 65535.0,
        DataType::U32 => v / 4294967295.0,
        DataType::F32 => v,
    }
}

/// Reads an accessor (sparse or not) as flat components; returns them and the component count
/// per element. f64 holds every u32 index exactly.
pub(super) fn read_accessor(
    acc: &Accessor,
    buffers: &[Vec<u8>],
) -> Result<(Vec<f64>, usize), String> {
    let dims = match acc.dimensions() {
        Dimensions::Scalar => 1,
        Dimensions::Vec2 => 2,
        Dimensions::Vec3 => 3,
        Dimensions::Vec4 => 4,
        other => {
            return Err(format!(
                "accessor {} has unsupported type {other:?}",
                acc.index()
            ))
        }
    };
    let ty = acc.data_type();
    let count = acc.count();
    let elem = ty.size() * dims;
    let mut out = Vec::new();
    match acc.view() {
        Some(view) => {
            let bytes = view_bytes(&view, buffers)?;
            let stride = view.stride().unwrap_or(elem);
            if stride < elem {
                return Err(format!(
                    "accessor {}: byte stride {stride} is below the element size {elem}",
                    acc.index()
                ));
            }
            read_strided(bytes, acc.offset(), stride, count, ty, dims, &mut out)
                .map_err(|e| format!("accessor {}: {e}", acc.index()))?;
        }
        None => {
            if count.saturating_mul(dims) > MAX_ZERO_FILL_COMPONENTS {
                return Err(format!(
                    "accessor {} has an implausible count {count}",
                    acc.index()
                ));
            }
            out.resize(count * dims, 0.0);
        }
    }
    if let Some(sparse) = acc.sparse() {
        let n = sparse.count();
        let idx = sparse.indices();
        let idx_ty = match idx.index_type() {
            gltf::accessor::sparse::IndexType::U8 => DataType::U8,
            gltf::accessor::sparse::IndexType::U16 => DataType::U16,
            gltf::accessor::sparse::IndexType::U32 => DataType::U32,
        };
        let mut targets = Vec::new();
        let idx_bytes = view_bytes(&idx.view(), buffers)?;
        read_strided(
            idx_bytes,
            idx.offset(),
            idx_ty.size(),
            n,
            idx_ty,
            1,
            &mut targets,
        )
        .map_err(|e| format!("accessor {} sparse indices: {e}", acc.index()))?;
        let vals = sparse.values();
        let mut values = Vec::new();
        let val_bytes = view_bytes(&vals.view(), buffers)?;
        read_strided(val_bytes, vals.offset(), elem, n, ty, dims, &mut values)
            .map_err(|e| format!("accessor {} sparse values: {e}", acc.index()))?;
        for (k, &t) in targets.iter().enumerate() {
            let t = t as usize;
            if t >= count {
                return Err(format!(
                    "accessor {} sparse index {t} >= count {count}",
                    acc.index()
                ));
            }
            out[t * dims..(t + 1) * dims].copy_from_slice(&values[k * dims..(k + 1) * dims]);
        }
    }
    if acc.normalized() {
        out.iter_mut().for_each(|v| *v = normalize(*v, ty));
    }
    Ok((out, dims))
}
