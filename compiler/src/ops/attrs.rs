//! Node attributes, converted once from protobuf and read by each op's `parse`.

use std::cell::RefCell;
use std::collections::BTreeMap;

use super::OpError;
use crate::ir::Tensor;

/// One attribute value.
#[derive(Clone, Debug, PartialEq)]
pub enum Attr {
    Float(f32),
    Int(i64),
    String(String),
    Tensor(Tensor),
    Floats(Vec<f32>),
    Ints(Vec<i64>),
    Strings(Vec<String>),
}

impl Attr {
    fn kind(&self) -> &'static str {
        match self {
            Attr::Float(_) => "FLOAT",
            Attr::Int(_) => "INT",
            Attr::String(_) => "STRING",
            Attr::Tensor(_) => "TENSOR",
            Attr::Floats(_) => "FLOATS",
            Attr::Ints(_) => "INTS",
            Attr::Strings(_) => "STRINGS",
        }
    }
}

/// The attributes of one node. Every read is recorded so that the importer can reject
/// attributes an op does not understand instead of silently ignoring them.
#[derive(Debug, Default)]
pub struct Attrs {
    map: BTreeMap<String, Attr>,
    read: RefCell<Vec<String>>,
}

macro_rules! getter {
    ($name:ident, $or:ident, $variant:ident, $t:ty, $kind:literal) => {
        #[doc = concat!("The `", $kind, "` attribute `name`, if present.")]
        pub fn $name(&self, name: &str) -> Result<Option<$t>, OpError> {
            match self.get(name) {
                None => Ok(None),
                Some(Attr::$variant(v)) => Ok(Some(v.clone())),
                Some(other) => Err(OpError::new(format!(
                    "attribute '{name}' must be {}, found {}",
                    $kind,
                    other.kind()
                ))),
            }
        }

        #[doc = concat!("The `", $kind, "` attribute `name`, or `default`.")]
        pub fn $or(&self, name: &str, default: $t) -> Result<$t, OpError> {
            Ok(self.$name(name)?.unwrap_or(default))
        }
    };
}

impl Attrs {
    pub fn new(map: BTreeMap<String, Attr>) -> Attrs {
        Attrs {
            map,
            read: RefCell::new(Vec::new()),
        }
    }

    fn get(&self, name: &str) -> Option<&Attr> {
        self.read.borrow_mut().push(name.to_string());
        self.map.get(name)
    }

    pub fn has(&self, name: &str) -> bool {
        self.get(name).is_some()
    }

    getter!(float, float_or, Float, f32, "FLOAT");
    getter!(int, int_or, Int, i64, "INT");
    getter!(string, string_or, String, String, "STRING");
    getter!(tensor, tensor_or, Tensor, Tensor, "TENSOR");
    getter!(floats, floats_or, Floats, Vec<f32>, "FLOATS");
    getter!(ints, ints_or, Ints, Vec<i64>, "INTS");
    getter!(strings, strings_or, Strings, Vec<String>, "STRINGS");

    /// A required attribute of any of the getters above.
    pub fn required<T>(
        &self,
        name: &str,
        get: impl Fn(&Attrs, &str) -> Result<Option<T>, OpError>,
    ) -> Result<T, OpError> {
        get(self, name)?.ok_or_else(|| OpError::new(format!("missing attribute '{name}'")))
    }

    /// Attribute names that were present but never read by the op's parser.
    pub fn unread(&self) -> Vec<String> {
        let read = self.read.borrow();
        self.map
            .keys()
            .filter(|k| !read.contains(k))
            .cloned()
            .collect()
    }

    /// The raw attribute, for ops such as `Constant` that accept one of several kinds.
    pub fn raw(&self, name: &str) -> Option<&Attr> {
        self.get(name)
    }
}
