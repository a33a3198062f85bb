//! The `.npz` dataset format: one dataset per file, arrays in C order, little endian.
//!
//! | array | dtype | shape | meaning |
//! |---|---|---|---|
//! | `speed` | f32 | `[N,12]` | history speed, m/s, oldest first (the last is "now") |
//! | `curvature` | f32 | `[N,12]` | history curvature, 1/m, left positive |
//! | `indicator` | i64 | `[N,12]` | 0 off, 1 left, 2 right |
//! | `vehicle_type` | i64 | `[N]` | 0 car, 1 van, 2 truck, 3 bus |
//! | `future` | f32 | `[N,10,2]` | ego-frame waypoints (x forward, y left, m) at 0.2 … 2.0 s |
//! | `future_speed` | f32 | `[N,10]` | per-step arc speed of `future`, m/s |
//! | `future_curvature` | f32 | `[N,10]` | per-step arc curvature of `future`, 1/m |
//! | `group` | i64 | `[N]` | track / scenario-file id, for splits |
//! | `behaviour` | i64 | `[N]` | [`Behaviour`] code, −1 for real data |
//! | `name` | u8 | `[L]` | the dataset's name, UTF-8 |
//!
//! `future_speed`/`future_curvature` are `kinematics::speed_curvature_of(future, 0.05, ..)`, so
//! `kinematics::integrate` of them reproduces `future`. They are not clipped: on real tracks,
//! position jitter at low speed gives some steps a curvature far outside ±0.25 1/m (about 5 %
//! of the NGSIM steps), which a binned target has to clip.
//!
//! `behaviour` codes: −1 unlabelled (real data), 0 cruise, 1 follow, 2 stop-and-go,
//! 3 lane change left, 4 lane change right, 5 turn left, 6 turn right, 7 roundabout, 8 stop. Entries are deflate-compressed (numpy's
//! `np.load` reads them as it reads `np.savez_compressed` output) and carry a fixed timestamp,
//! so the same dataset always gives the same bytes.

use std::fs::File;
use std::io::{self, BufReader, BufWriter, Read, Seek, Write};
use std::path::Path;

use crate::npz::{NpzArchive, NpzWriter};

use super::{Behaviour, DataError, Dataset};
use crate::types::{HISTORY_LEN, Indicator, STEPS, VehicleType};

/// Array names in the order they are written.
pub const ARRAYS: [&str; 10] = [
    "name",
    "speed",
    "curvature",
    "indicator",
    "vehicle_type",
    "future",
    "future_speed",
    "future_curvature",
    "group",
    "behaviour",
];

impl Dataset {
    /// Writes the dataset to `path` (see the module docs for the schema).
    pub fn write_npz(&self, path: impl AsRef<Path>) -> Result<(), DataError> {
        let path = path.as_ref();
        let io_err = |error| DataError::Io {
            path: path.to_path_buf(),
            error,
        };
        let file = File::create(path).map_err(io_err)?;
        let mut w = BufWriter::new(file);
        self.write_npz_to(&mut w).map_err(io_err)?;
        w.flush().map_err(io_err)
    }

    /// Writes the `.npz` bytes to any seekable writer.
    pub fn write_npz_to<W: Write + Seek>(&self, writer: W) -> io::Result<()> {
        let n = self.len() as u64;
        let h = HISTORY_LEN as u64;
        let t = STEPS as u64;
        let mut npz = NpzWriter::new(writer);
        let name = self.name.as_bytes();
        put(&mut npz, "name", &[name.len() as u64], name.iter().copied())?;
        put(
            &mut npz,
            "speed",
            &[n, h],
            self.speed.iter().flatten().copied(),
        )?;
        put(
            &mut npz,
            "curvature",
            &[n, h],
            self.curvature.iter().flatten().copied(),
        )?;
        put(
            &mut npz,
            "indicator",
            &[n, h],
            self.indicator.iter().flatten().map(|i| i.code()),
        )?;
        put(
            &mut npz,
            "vehicle_type",
            &[n],
            self.vehicle_type.iter().map(|v| v.code()),
        )?;
        put(
            &mut npz,
            "future",
            &[n, t, 2],
            self.future.iter().flatten().flatten().copied(),
        )?;
        put(
            &mut npz,
            "future_speed",
            &[n, t],
            self.future_speed.iter().flatten().copied(),
        )?;
        put(
            &mut npz,
            "future_curvature",
            &[n, t],
            self.future_curvature.iter().flatten().copied(),
        )?;
        put(&mut npz, "group", &[n], self.group.iter().copied())?;
        put(&mut npz, "behaviour", &[n], self.behaviour.iter().copied())?;
        npz.finish()?;
        Ok(())
    }

    /// Reads a dataset written by [`Dataset::write_npz`] (or by numpy with the same schema),
    /// checking every array's presence, dtype, shape and value range.
    pub fn read_npz(path: impl AsRef<Path>) -> Result<Self, DataError> {
        let path = path.as_ref();
        let file = File::open(path).map_err(|error| DataError::Io {
            path: path.to_path_buf(),
            error,
        })?;
        let mut npz = NpzArchive::new(BufReader::new(file)).map_err(|e| DataError::File {
            path: path.to_path_buf(),
            message: format!("not an .npz (zip) archive: {e}"),
        })?;
        let mut r = ArrayReader {
            npz: &mut npz,
            path,
        };
        let name_bytes: Vec<u8> = r.read("name", None)?;
        let name = String::from_utf8(name_bytes).map_err(|_| r.err("name", "not UTF-8".into()))?;
        let speed: Vec<f32> = r.read("speed", Some(&[HISTORY_LEN]))?;
        let n = speed.len() / HISTORY_LEN;
        let curvature: Vec<f32> = r.read_n("curvature", n, &[HISTORY_LEN])?;
        let indicator: Vec<i64> = r.read_n("indicator", n, &[HISTORY_LEN])?;
        let vehicle_type: Vec<i64> = r.read_n("vehicle_type", n, &[])?;
        let future: Vec<f32> = r.read_n("future", n, &[STEPS, 2])?;
        let future_speed: Vec<f32> = r.read_n("future_speed", n, &[STEPS])?;
        let future_curvature: Vec<f32> = r.read_n("future_curvature", n, &[STEPS])?;
        let group: Vec<i64> = r.read_n("group", n, &[])?;
        let behaviour: Vec<i64> = r.read_n("behaviour", n, &[])?;

        for (array, values) in [
            ("speed", &speed),
            ("curvature", &curvature),
            ("future", &future),
            ("future_speed", &future_speed),
            ("future_curvature", &future_curvature),
        ] {
            if let Some(k) = values.iter().position(|v| !v.is_finite()) {
                return Err(r.err(array, format!("element {k} is {}", values[k])));
            }
        }
        let indicator = indicator
            .iter()
            .enumerate()
            .map(|(k, &c)| {
                Indicator::from_code(c)
                    .ok_or_else(|| r.err("indicator", format!("element {k} is {c}, not 0, 1 or 2")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let vehicle_type = vehicle_type
            .iter()
            .enumerate()
            .map(|(k, &c)| {
                VehicleType::from_code(c)
                    .ok_or_else(|| r.err("vehicle_type", format!("element {k} is {c}, not 0..=3")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        if let Some(k) = behaviour
            .iter()
            .position(|&c| Behaviour::from_code(c).is_none())
        {
            return Err(r.err(
                "behaviour",
                format!(
                    "element {k} is {}, not a behaviour code (-1..=8)",
                    behaviour[k]
                ),
            ));
        }

        Ok(Self {
            name,
            speed: rows(&speed),
            curvature: rows(&curvature),
            indicator: rows(&indicator),
            vehicle_type,
            future: future
                .chunks_exact(2 * STEPS)
                .map(|c| std::array::from_fn(|j| [c[2 * j], c[2 * j + 1]]))
                .collect(),
            future_speed: rows(&future_speed),
            future_curvature: rows(&future_curvature),
            group,
            behaviour,
        })
    }
}

fn put<T, W>(
    npz: &mut NpzWriter<W>,
    name: &str,
    shape: &[u64],
    data: impl IntoIterator<Item = T>,
) -> io::Result<()>
where
    T: npyz::AutoSerialize,
    W: Write + Seek,
{
    npz.put(name, shape, data)
}

fn rows<T: Copy, const K: usize>(flat: &[T]) -> Vec<[T; K]> {
    flat.chunks_exact(K)
        .map(|c| std::array::from_fn(|j| c[j]))
        .collect()
}

struct ArrayReader<'a, R: Read + Seek> {
    npz: &'a mut NpzArchive<R>,
    path: &'a Path,
}

impl<R: Read + Seek> ArrayReader<'_, R> {
    fn err(&self, array: &str, message: String) -> DataError {
        DataError::Npz {
            path: self.path.to_path_buf(),
            array: array.to_string(),
            message,
        }
    }

    /// Reads array `name`, whose shape must be `[N, inner...]` for some N (or `[N]` when
    /// `inner` is `None`).
    fn read<T: npyz::Deserialize>(
        &mut self,
        name: &str,
        inner: Option<&[usize]>,
    ) -> Result<Vec<T>, DataError> {
        let path = self.path;
        let err = |message: String| DataError::Npz {
            path: path.to_path_buf(),
            array: name.to_string(),
            message,
        };
        let file = match self.npz.by_name(name) {
            Ok(Some(f)) => f,
            Ok(None) => return Err(err("missing".into())),
            Err(e) => return Err(err(format!("cannot read: {e}"))),
        };
        let shape = file.shape().to_vec();
        let dtype = file.dtype().descr();
        if file.order() != npyz::Order::C && shape.len() > 1 {
            return Err(err("Fortran order; C order expected".into()));
        }
        let inner = inner.unwrap_or(&[]);
        let ok = shape.len() == 1 + inner.len()
            && shape[1..].iter().zip(inner).all(|(&a, &b)| a == b as u64);
        if !ok {
            return Err(err(format!("shape {shape:?}, expected [N{}]", dims(inner))));
        }
        let data: Result<Vec<T>, _> = file.into_vec();
        data.map_err(|e| err(format!("dtype {dtype}: {e}")))
    }

    /// Like [`Self::read`] with N fixed to `n`.
    fn read_n<T: npyz::Deserialize>(
        &mut self,
        name: &str,
        n: usize,
        inner: &[usize],
    ) -> Result<Vec<T>, DataError> {
        let v = self.read(name, Some(inner))?;
        let per: usize = inner.iter().product();
        if v.len() != n * per {
            return Err(self.err(
                name,
                format!("{} rows, but `speed` has {n}", v.len() / per.max(1)),
            ));
        }
        Ok(v)
    }
}

fn dims(inner: &[usize]) -> String {
    inner.iter().map(|d| format!(",{d}")).collect()
}
