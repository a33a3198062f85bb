//! Ops that have no lowering yet: codegen reports them with a clear error.

use super::lower::Lower;

impl Lower for crate::ops::clip::Clip {}
impl Lower for crate::ops::modulo::Mod {}
