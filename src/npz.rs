//! `.npz` files (numpy's zip of `.npy` arrays), shared by the datasets and the AEB sets: `npyz`
//! reads and writes each `.npy` entry, `zip` (deflate only, pure Rust) holds them. Entries are
//! deflate-compressed (numpy's `np.load` reads them like `np.savez_compressed` output) and carry
//! a fixed timestamp, so identical arrays always give identical bytes.

use std::fs::File;
use std::io::{self, BufReader, Read, Seek, Write};
use std::path::Path;

use npyz::WriterBuilder;
use zip::write::SimpleFileOptions;
use zip::{CompressionMethod, DateTime, ZipArchive, ZipWriter};

/// Writes arrays into a new `.npz`.
pub struct NpzWriter<W: Write + Seek> {
    zip: ZipWriter<W>,
}

impl<W: Write + Seek> NpzWriter<W> {
    pub fn new(w: W) -> Self {
        Self {
            zip: ZipWriter::new(w),
        }
    }

    /// Starts entry `name.npy`: deflated, with a fixed timestamp.
    fn start(&mut self, name: &str) -> io::Result<()> {
        let options = SimpleFileOptions::default()
            .compression_method(CompressionMethod::Deflated)
            .last_modified_time(DateTime::default());
        self.zip
            .start_file(format!("{name}.npy"), options)
            .map_err(io::Error::other)
    }

    /// Adds array `name` of `shape` (C order) with the elements of `data`.
    pub fn put<T: npyz::AutoSerialize>(
        &mut self,
        name: &str,
        shape: &[u64],
        data: impl IntoIterator<Item = T>,
    ) -> io::Result<()> {
        self.start(name)?;
        let mut w = npyz::WriteOptions::new()
            .default_dtype()
            .shape(shape)
            .writer(&mut self.zip)
            .begin_nd()?;
        w.extend(data)?;
        w.finish()
    }

    /// Adds an entry `name.npy` holding `npy` as given (for tools that copy or patch files).
    pub fn put_raw(&mut self, name: &str, npy: &[u8]) -> io::Result<()> {
        self.start(name)?;
        self.zip.write_all(npy)
    }

    /// Writes the archive's directory and returns the writer.
    pub fn finish(self) -> io::Result<W> {
        self.zip.finish().map_err(io::Error::other)
    }
}

/// Reads arrays from an `.npz`.
pub struct NpzArchive<R: Read + Seek> {
    zip: ZipArchive<R>,
}

impl NpzWriter<io::BufWriter<File>> {
    pub fn create(path: impl AsRef<Path>) -> io::Result<Self> {
        Ok(Self::new(io::BufWriter::new(File::create(path)?)))
    }
}

impl NpzArchive<BufReader<File>> {
    pub fn open(path: impl AsRef<Path>) -> io::Result<Self> {
        Self::new(BufReader::new(File::open(path)?))
    }
}

impl<R: Read + Seek> NpzArchive<R> {
    /// Fails when `r` is not a zip archive.
    pub fn new(r: R) -> io::Result<Self> {
        Ok(Self {
            zip: ZipArchive::new(r).map_err(io::Error::other)?,
        })
    }

    /// The arrays' names (entries `NAME.npy`), in archive order.
    pub fn array_names(&self) -> impl Iterator<Item = String> + '_ {
        self.zip
            .file_names()
            .filter_map(|f| f.ok()?.strip_suffix(".npy").map(str::to_string))
    }

    /// The bytes of entry `name.npy` as stored (the `.npy` file), `None` when absent.
    pub fn raw(&mut self, name: &str) -> io::Result<Option<Vec<u8>>> {
        match self.zip.by_name(&format!("{name}.npy")) {
            Ok(mut f) => {
                let mut v = Vec::new();
                f.read_to_end(&mut v)?;
                Ok(Some(v))
            }
            Err(zip::result::ZipError::FileNotFound) => Ok(None),
            Err(e) => Err(io::Error::other(e)),
        }
    }

    /// Array `name`, `None` when the archive has no such entry.
    pub fn by_name(&mut self, name: &str) -> io::Result<Option<npyz::NpyFile<impl Read + '_>>> {
        match self.zip.by_name(&format!("{name}.npy")) {
            Ok(f) => npyz::NpyFile::new(f).map(Some),
            Err(zip::result::ZipError::FileNotFound) => Ok(None),
            Err(e) => Err(io::Error::other(e)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_missing_arrays() {
        let mut w = NpzWriter::new(io::Cursor::new(Vec::new()));
        w.put("a", &[2, 3], (0..6).map(|i| i as f32 * 0.5)).unwrap();
        w.put("b", &[4], [1i64, -2, 3, -4]).unwrap();
        let bytes = w.finish().unwrap().into_inner();
        let mut again = NpzWriter::new(io::Cursor::new(Vec::new()));
        again
            .put("a", &[2, 3], (0..6).map(|i| i as f32 * 0.5))
            .unwrap();
        again.put("b", &[4], [1i64, -2, 3, -4]).unwrap();
        assert_eq!(
            again.finish().unwrap().into_inner(),
            bytes,
            "deterministic bytes"
        );

        let mut r = NpzArchive::new(io::Cursor::new(bytes)).unwrap();
        let a = r.by_name("a").unwrap().unwrap();
        assert_eq!(a.shape(), &[2, 3]);
        assert_eq!(a.into_vec::<f32>().unwrap(), [0.0, 0.5, 1.0, 1.5, 2.0, 2.5]);
        let b = r.by_name("b").unwrap().unwrap();
        assert_eq!(b.into_vec::<i64>().unwrap(), [1, -2, 3, -4]);
        assert!(r.by_name("c").unwrap().is_none());
        assert!(NpzArchive::new(io::Cursor::new(b"not a zip".to_vec())).is_err());
    }
}
