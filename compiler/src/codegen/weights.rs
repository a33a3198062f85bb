//! The weight blob: every constant a kernel reads, packed once (identical constants share one
//! region), little-endian, one section per element type, each section and region aligned to
//! 64 bytes. The generated module reinterprets the embedded bytes as a `#[repr(C)]` struct of
//! arrays, so weights stay in flash and are never copied.

use std::collections::{BTreeMap, HashMap};

use super::plan::{ALIGN_BYTES, Region};
use crate::ir::{DType, Tensor};

#[derive(Default)]
pub struct WeightBlob {
    /// Little-endian bytes per section.
    sections: BTreeMap<DType, Vec<u8>>,
    dedup: HashMap<(DType, Vec<u8>), Region>,
    /// Bytes of distinct constants before padding.
    pub payload_bytes: usize,
}

/// The tensor's elements as little-endian bytes.
pub(crate) fn le_bytes(t: &Tensor) -> Vec<u8> {
    t.data().to_le_bytes()
}

impl WeightBlob {
    /// Adds a constant (or finds an identical one) and returns its region.
    pub fn add(&mut self, t: &Tensor) -> Region {
        let dtype = t.dtype();
        let bytes = le_bytes(t);
        if let Some(r) = self.dedup.get(&(dtype, bytes.clone())) {
            return *r;
        }
        let sec = self.sections.entry(dtype).or_default();
        let start = sec.len().div_ceil(ALIGN_BYTES) * ALIGN_BYTES;
        sec.resize(start, 0);
        sec.extend_from_slice(&bytes);
        self.payload_bytes += bytes.len();
        let r = Region {
            dtype,
            offset: start / dtype.size(),
            len: t.numel(),
        };
        self.dedup.insert((dtype, bytes), r);
        r
    }

    /// Elements per section, each padded to the alignment; in section order.
    pub fn sections(&self) -> Vec<(DType, usize)> {
        self.sections
            .iter()
            .map(|(d, b)| (*d, b.len().div_ceil(ALIGN_BYTES) * ALIGN_BYTES / d.size()))
            .collect()
    }

    /// The blob: sections in order, each padded to the alignment.
    pub fn bytes(&self) -> Vec<u8> {
        let mut out = Vec::new();
        for b in self.sections.values() {
            out.extend_from_slice(b);
            out.resize(out.len().div_ceil(ALIGN_BYTES) * ALIGN_BYTES, 0);
        }
        out
    }
}
