//! A minimal reader for NumPy `.npy` files (format versions 1-3) holding little-endian float32
//! arrays in C order: just enough for the Redwood depth-noise table, with errors naming the file.

use crate::error::SimError;
use std::path::Path;

/// A parsed Python literal from the header dict (only the kinds numpy writes there).
#[derive(Clone, Debug, PartialEq)]
enum PyVal {
    Str(String),
    Bool(bool),
    Int(u64),
    Tuple(Vec<PyVal>),
}

struct Lexer<'a> {
    s: &'a [u8],
    i: usize,
}

impl Lexer<'_> {
    fn skip_ws(&mut self) {
        while self.i < self.s.len() && self.s[self.i].is_ascii_whitespace() {
            self.i += 1;
        }
    }

    fn peek(&mut self) -> Option<u8> {
        self.skip_ws();
        self.s.get(self.i).copied()
    }

    fn expect(&mut self, c: u8) -> Result<(), String> {
        match self.peek() {
            Some(x) if x == c => {
                self.i += 1;
                Ok(())
            }
            other => Err(format!(
                "header: expected '{}' at byte {}, found {:?}",
                c as char,
                self.i,
                other.map(|b| b as char)
            )),
        }
    }

    fn value(&mut self) -> Result<PyVal, String> {
        match self.peek() {
            Some(q @ (b'\'' | b'"')) => {
                self.i += 1;
                let start = self.i;
                while self.i < self.s.len() && self.s[self.i] != q {
                    self.i += 1;
                }
                if self.i >= self.s.len() {
                    return Err("header: unterminated string".into());
                }
                let text = String::from_utf8_lossy(&self.s[start..self.i]).into_owned();
                self.i += 1;
                Ok(PyVal::Str(text))
            }
            Some(b'(') => {
                self.i += 1;
                let mut items = Vec::new();
                while self.peek() != Some(b')') {
                    items.push(self.value()?);
                    if self.peek() == Some(b',') {
                        self.i += 1;
                    } else if self.peek() != Some(b')') {
                        return Err(format!("header: expected ',' or ')' at byte {}", self.i));
                    }
                }
                self.i += 1;
                Ok(PyVal::Tuple(items))
            }
            Some(c) if c.is_ascii_alphanumeric() => {
                let start = self.i;
                while self.i < self.s.len()
                    && (self.s[self.i].is_ascii_alphanumeric() || self.s[self.i] == b'_')
                {
                    self.i += 1;
                }
                let word = std::str::from_utf8(&self.s[start..self.i]).unwrap_or("");
                match word {
                    "True" => Ok(PyVal::Bool(true)),
                    "False" => Ok(PyVal::Bool(false)),
                    // numpy may write shape entries as `80L` on Python 2
                    _ => word
                        .trim_end_matches('L')
                        .parse::<u64>()
                        .map(PyVal::Int)
                        .map_err(|_| format!("header: unexpected token '{word}'")),
                }
            }
            other => Err(format!(
                "header: unexpected {:?} at byte {}",
                other.map(|b| b as char),
                self.i
            )),
        }
    }

    fn dict(&mut self) -> Result<Vec<(String, PyVal)>, String> {
        self.expect(b'{')?;
        let mut entries = Vec::new();
        while self.peek() != Some(b'}') {
            let PyVal::Str(key) = self.value()? else {
                return Err("header: dict key is not a string".into());
            };
            self.expect(b':')?;
            entries.push((key, self.value()?));
            if self.peek() == Some(b',') {
                self.i += 1;
            } else if self.peek() != Some(b'}') {
                return Err(format!("header: expected ',' or '}}' at byte {}", self.i));
            }
        }
        Ok(entries)
    }
}

/// Reads a `<f4`, C-order `.npy` file: its shape and its values.
pub fn read_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>), SimError> {
    let bytes = std::fs::read(path).map_err(|e| SimError::io(path, e))?;
    parse_f32(&bytes).map_err(|msg| SimError::file(path, msg))
}

/// Parses the bytes of a `.npy` file; errors are plain messages the caller ties to a file.
pub fn parse_f32(bytes: &[u8]) -> Result<(Vec<usize>, Vec<f32>), String> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err("not a .npy file (bad magic)".into());
    }
    let major = bytes[6];
    let (header_len, header_start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        _ => return Err(format!("unsupported .npy format version {major}")),
    };
    let data_start = header_start + header_len;
    if bytes.len() < data_start {
        return Err("truncated .npy header".into());
    }
    let entries = Lexer {
        s: &bytes[header_start..data_start],
        i: 0,
    }
    .dict()?;
    let get = |k: &str| entries.iter().find(|(key, _)| key == k).map(|(_, v)| v);
    match get("descr") {
        Some(PyVal::Str(d)) if d == "<f4" => {}
        Some(PyVal::Str(d)) => {
            return Err(format!("dtype '{d}' is not little-endian float32 '<f4'"))
        }
        _ => return Err("header has no string 'descr'".into()),
    }
    match get("fortran_order") {
        Some(PyVal::Bool(false)) => {}
        Some(PyVal::Bool(true)) => return Err("Fortran-order arrays are not supported".into()),
        _ => return Err("header has no boolean 'fortran_order'".into()),
    }
    let shape: Vec<usize> = match get("shape") {
        Some(PyVal::Tuple(items)) => items
            .iter()
            .map(|v| match v {
                PyVal::Int(n) => Ok(*n as usize),
                _ => Err("shape entries must be integers".to_string()),
            })
            .collect::<Result<_, _>>()?,
        _ => return Err("header has no tuple 'shape'".into()),
    };
    let count = shape
        .iter()
        .try_fold(1usize, |acc, &n| acc.checked_mul(n))
        .ok_or("shape overflows")?;
    let need = count.checked_mul(4).ok_or("shape overflows")?;
    let data = &bytes[data_start..];
    if data.len() < need {
        return Err(format!(
            "truncated: {} data bytes for shape {shape:?}, expected {need}",
            data.len()
        ));
    }
    if data.len() > need {
        return Err(format!(
            "{} unexpected bytes after the array data",
            data.len() - need
        ));
    }
    let values = data
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Ok((shape, values))
}

/// The bytes of a version-1 `<f4` `.npy` file (for tests and for writing synthetic tables).
pub fn encode_f32(shape: &[usize], values: &[f32]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|n| n.to_string()).collect();
    let tuple = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {tuple}, }}");
    // numpy pads the header with spaces and a newline so the data starts on a 64-byte boundary
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}
