//! Minimal `.npy` (NumPy format 1.0/2.0) reading and writing for little-endian float arrays: enough for
//! the golden data, the `awm fbank` output and the Python training code that reads it.

use std::io::{Read, Write};
use std::path::Path;

use crate::AudioError;

/// A dense little-endian float array read from a `.npy` file, widened to f64.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    /// The shape, C order.
    pub shape: Vec<usize>,
    /// The values, C order.
    pub data: Vec<f64>,
}

fn bad(path: &Path, why: impl Into<String>) -> AudioError {
    AudioError::Npy {
        path: path.display().to_string(),
        why: why.into(),
    }
}

/// Reads a `<f4` or `<f8` C-order array.
pub fn read_npy(path: &Path) -> Result<NpyArray, AudioError> {
    let mut bytes = Vec::new();
    std::fs::File::open(path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .map_err(|e| bad(path, e.to_string()))?;
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(bad(path, "not a .npy file (bad magic)"));
    }
    let (hlen, hstart) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => return Err(bad(path, format!("unsupported .npy version {v}"))),
    };
    let header = bytes
        .get(hstart..hstart + hlen)
        .ok_or_else(|| bad(path, "truncated header"))?;
    let header = std::str::from_utf8(header).map_err(|_| bad(path, "header is not UTF-8"))?;
    let field = |key: &str| -> Option<&str> {
        let at = header.find(&format!("'{key}'"))? + key.len() + 2;
        let rest = header[at..].trim_start().strip_prefix(':')?.trim_start();
        Some(rest)
    };
    let descr = field("descr").ok_or_else(|| bad(path, "header has no descr"))?;
    let width = if descr.starts_with("'<f4'") {
        4
    } else if descr.starts_with("'<f8'") {
        8
    } else {
        return Err(bad(path, format!("dtype {descr:.6} is not <f4 or <f8")));
    };
    if field("fortran_order").is_some_and(|v| v.starts_with("True")) {
        return Err(bad(path, "Fortran order is not supported"));
    }
    let shape_txt = field("shape").ok_or_else(|| bad(path, "header has no shape"))?;
    let close = shape_txt.find(')').ok_or_else(|| bad(path, "bad shape"))?;
    let shape = shape_txt[1..close]
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| bad(path, format!("bad dimension {s:?}")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let count: usize = shape.iter().product();
    let body = &bytes[hstart + hlen..];
    if body.len() != count * width {
        return Err(bad(
            path,
            format!(
                "body is {} bytes, shape {shape:?} needs {}",
                body.len(),
                count * width
            ),
        ));
    }
    let data = if width == 4 {
        body.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64)
            .collect()
    } else {
        body.chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
            .collect()
    };
    Ok(NpyArray { shape, data })
}

/// Writes a `<f4` C-order array of the given shape.
pub fn write_npy_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<(), AudioError> {
    write_npy(path, "<f4", shape, data.len(), |out| {
        for v in data {
            out.extend_from_slice(&v.to_le_bytes());
        }
    })
}

/// Writes a `|u1` (uint8) C-order array of the given shape (camera frames, masks).
pub fn write_npy_u8(path: &Path, shape: &[usize], data: &[u8]) -> Result<(), AudioError> {
    write_npy(path, "|u1", shape, data.len(), |out| {
        out.extend_from_slice(data)
    })
}

/// NumPy format 1.0: magic, version, header length, the header dict padded with spaces so that
/// the data starts on a 64-byte boundary, then the little-endian values that `body` appends.
fn write_npy(
    path: &Path,
    descr: &str,
    shape: &[usize],
    count: usize,
    body: impl FnOnce(&mut Vec<u8>),
) -> Result<(), AudioError> {
    if shape.iter().product::<usize>() != count {
        return Err(bad(
            path,
            format!("{count} values do not fill shape {shape:?}"),
        ));
    }
    let dims = match shape {
        [one] => format!("({one},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(usize::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {dims}, }}");
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let hlen = u16::try_from(header.len()).map_err(|_| bad(path, "header too long"))?;
    let mut out = Vec::with_capacity(10 + header.len() + count * 4);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&hlen.to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    body(&mut out);
    std::fs::File::create(path)
        .and_then(|mut f| f.write_all(&out))
        .map_err(|e| bad(path, e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_alignment() {
        let dir = std::env::temp_dir().join(format!("awm-npy-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.npy");
        let data: Vec<f32> = (0..12).map(|i| i as f32 * 0.5 - 1.0).collect();
        write_npy_f32(&p, &[3, 4], &data).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(
            (bytes.len() - 12 * 4) % 64,
            0,
            "header must be 64-byte aligned"
        );
        let a = read_npy(&p).unwrap();
        assert_eq!(a.shape, vec![3, 4]);
        assert_eq!(a.data, data.iter().map(|&x| x as f64).collect::<Vec<_>>());
        write_npy_f32(&p, &[5], &data[..5]).unwrap();
        assert_eq!(read_npy(&p).unwrap().shape, vec![5]);
        assert!(write_npy_f32(&p, &[5, 5], &data).is_err());
        std::fs::write(&p, b"hello").unwrap();
        let e = read_npy(&p).unwrap_err().to_string();
        assert!(e.contains("a.npy") && e.contains("magic"), "{e}");
    }
}
