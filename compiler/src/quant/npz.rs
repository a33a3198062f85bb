//! `.npz` files: a zip of `.npy` arrays (numpy's `np.savez`). Reads and writes the plain npy
//! format (versions 1–3, little-endian or byte-sized element types, C order), stored or
//! deflated members; no C libraries.

use std::io::{Read, Write};
use std::path::Path;

use crate::error::{Error, Result};
use crate::ir::{DType, Data, Tensor};

fn bad(path: &Path, msg: String) -> Error {
    Error::Model {
        model: path.display().to_string(),
        msg,
    }
}

/// Every array of an `.npz`, in archive order, named without the `.npy` suffix.
pub fn read(path: &Path) -> Result<Vec<(String, Tensor)>> {
    let file = std::fs::File::open(path).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut zip =
        zip::ZipArchive::new(file).map_err(|e| bad(path, format!("not an .npz (zip): {e}")))?;
    let mut out = Vec::new();
    for i in 0..zip.len() {
        let mut f = zip
            .by_index(i)
            .map_err(|e| bad(path, format!("zip member {i}: {e}")))?;
        let name = f
            .name()
            .map_err(|e| bad(path, format!("zip member {i}: {e}")))?
            .to_string();
        let Some(stem) = name.strip_suffix(".npy") else {
            continue;
        };
        let stem = stem.to_string();
        let mut bytes = Vec::new();
        f.read_to_end(&mut bytes)
            .map_err(|e| bad(path, format!("member '{name}': {e}")))?;
        let t = parse_npy(&bytes).map_err(|e| bad(path, format!("array '{stem}': {e}")))?;
        out.push((stem, t));
    }
    Ok(out)
}

/// Parses one `.npy` file's bytes.
pub fn parse_npy(b: &[u8]) -> std::result::Result<Tensor, String> {
    if b.len() < 10 || &b[..6] != b"\x93NUMPY" {
        return Err("not an .npy array (bad magic)".into());
    }
    let (hlen, start) = match b[6] {
        1 => (u16::from_le_bytes([b[8], b[9]]) as usize, 10usize),
        2 | 3 if b.len() >= 12 => (u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize, 12),
        v => return Err(format!("unsupported .npy version {v}")),
    };
    let header = b
        .get(start..start.saturating_add(hlen))
        .ok_or("truncated .npy header")?;
    let header = std::str::from_utf8(header).map_err(|_| "the .npy header is not text")?;
    let field = |key: &str| -> std::result::Result<&str, String> {
        let at = header
            .find(&format!("'{key}'"))
            .ok_or_else(|| format!("the .npy header has no '{key}'"))?;
        let rest = &header[at + key.len() + 2..];
        let colon = rest.find(':').ok_or("malformed .npy header")?;
        Ok(rest[colon + 1..].trim_start())
    };
    let descr = field("descr")?;
    let descr = descr
        .strip_prefix('\'')
        .and_then(|d| d.split('\'').next())
        .ok_or("malformed 'descr'")?;
    if field("fortran_order")?.starts_with("True") {
        return Err("Fortran-order arrays are not supported (save C order)".into());
    }
    let shape_s = field("shape")?;
    let shape_s = shape_s
        .strip_prefix('(')
        .and_then(|s| s.split(')').next())
        .ok_or("malformed 'shape'")?;
    let shape = shape_s
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| format!("bad dimension '{s}'"))
        })
        .collect::<std::result::Result<Vec<usize>, String>>()?;
    let dtype = match descr {
        "<f4" => DType::F32,
        "<f8" => DType::F64,
        "<i8" => DType::I64,
        "<i4" => DType::I32,
        "|i1" => DType::I8,
        "|u1" => DType::U8,
        "|b1" => DType::Bool,
        d => {
            return Err(format!(
                "unsupported element type '{d}' (use <f4, <f8, <i8, <i4, |i1, |u1 or |b1)"
            ));
        }
    };
    let n = crate::ir::numel(&shape)?;
    let need = n.checked_mul(dtype.size()).ok_or("array too large")?;
    let data = b
        .get(start + hlen..)
        .filter(|d| d.len() >= need)
        .ok_or_else(|| format!("truncated data: {} elements of {dtype} expected", n))?;
    Tensor::new(shape, Data::from_le_bytes(dtype, &data[..need])?)
}

fn descr(d: DType) -> &'static str {
    match d {
        DType::F32 => "<f4",
        DType::F64 => "<f8",
        DType::I64 => "<i8",
        DType::I32 => "<i4",
        DType::I8 => "|i1",
        DType::U8 => "|u1",
        DType::Bool => "|b1",
    }
}

/// One `.npy` file (version 1, header padded to 64 bytes).
pub fn npy_bytes(t: &Tensor) -> Vec<u8> {
    let dims: Vec<String> = t.shape().iter().map(|d| d.to_string()).collect();
    let shape = match dims.len() {
        1 => format!("({},)", dims[0]),
        _ => format!("({})", dims.join(", ")),
    };
    let mut h = format!(
        "{{'descr': '{}', 'fortran_order': False, 'shape': {shape}, }}",
        descr(t.dtype())
    );
    while (10 + h.len() + 1) % 64 != 0 {
        h.push(' ');
    }
    h.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(h.len() as u16).to_le_bytes());
    out.extend_from_slice(h.as_bytes());
    out.extend_from_slice(&t.data().to_le_bytes());
    out
}

/// Writes `arrays` as an `.npz` (deflated, fixed timestamps: identical inputs give identical
/// files).
pub fn write(path: &Path, arrays: &[(String, Tensor)]) -> Result<()> {
    let io = |source| Error::Io {
        path: path.to_path_buf(),
        source,
    };
    let file = std::fs::File::create(path).map_err(io)?;
    let mut zip = zip::ZipWriter::new(file);
    // A fixed timestamp: identical arrays give identical bytes.
    let opts = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated)
        .last_modified_time(zip::DateTime::default());
    for (name, t) in arrays {
        zip.start_file(format!("{name}.npy"), opts)
            .map_err(|e| bad(path, format!("array '{name}': {e}")))?;
        zip.write_all(&npy_bytes(t)).map_err(io)?;
    }
    zip.finish()
        .map_err(|e| bad(path, format!("finishing the zip: {e}")))?;
    Ok(())
}
