//! Code generation: a simplified graph becomes one Rust module (straight-line calls into
//! `blind-runtime`, typed `Inputs`/`Outputs`, a static `Arena`) plus its weight blob.
//!
//! | module | what |
//! |---|---|
//! | [`lower`] | the [`Lower`] facet each op implements, and the operand-binding context |
//! | [`plan`] | storage of every value; arena sharing by liveness |
//! | [`weights`] | the packed weight blob |
//! | [`names`] | Rust identifiers for ONNX names |

pub mod lower;
pub mod names;
pub mod plan;
pub mod sampler;
pub mod weights;

pub use lower::{Lower, LowerCx, NodeView, Rule};

use proc_macro2::TokenStream;
use quote::{format_ident, quote};

use crate::error::{Error, NodeProblem, Result};
use crate::ir::{DType, Graph, TensorType, ValueId};
use crate::passes;
use lower::{f32_lit, ident, lit, pool_field, pool_var, rust_type};
use plan::Storage;
use weights::WeightBlob;

/// Code generation options.
#[derive(Clone, Debug)]
pub struct Options {
    /// The module name: the generated files are `<module>.rs` and `<module>.weights.bin`.
    pub module: String,
    /// Nodes per generated function: keeps functions small so rustc stays fast.
    pub nodes_per_fn: usize,
}

impl Options {
    pub fn new(module: &str) -> Options {
        Options {
            module: module.to_string(),
            nodes_per_fn: 24,
        }
    }
}

/// What a generated module costs.
#[derive(Clone, Debug, Default)]
pub struct Report {
    pub arena_bytes: usize,
    pub arena_lower_bound_bytes: usize,
    pub arena_naive_bytes: usize,
    pub weight_bytes: usize,
    /// Bytes of the distinct constants the kernels read, before alignment padding.
    pub weight_payload_bytes: usize,
    /// Bytes of the distinct constants the graph's nodes read (the parameters after folding
    /// and fusion).
    pub parameter_bytes: usize,
    pub flops: u64,
    pub kernel_calls: usize,
    pub lines: usize,
    /// For a flow head: its sampler's Euler steps, in words.
    pub sampler: Option<String>,
    /// For a flow head: the work of one `sample`, part by part.
    pub sample_flops: Option<SampleFlops>,
}

/// Floating-point operations of a flow head's `sample` (a multiply-add counts 2).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SampleFlops {
    /// The token-only part, once per `sample`.
    pub prelude: u64,
    /// The time-only part for one candidate, once per Euler step (0 when the step computes it).
    pub time: u64,
    /// The rest, once per Euler step.
    pub step: u64,
    /// Euler steps.
    pub steps: u64,
}

impl SampleFlops {
    /// The whole `sample`: `prelude + steps · (time + step)`.
    pub fn total(&self) -> u64 {
        self.prelude.saturating_add(
            self.steps
                .saturating_mul(self.time.saturating_add(self.step)),
        )
    }
}

/// A generated module.
pub struct Generated {
    /// Formatted Rust source of `<module>.rs`.
    pub source: String,
    /// The weight blob `<module>.weights.bin`.
    pub weights: Vec<u8>,
    /// Further files `<module>.rs` includes (name, bytes), e.g. a second weight blob.
    pub extra_files: Vec<(String, Vec<u8>)>,
    pub report: Report,
}

impl Generated {
    pub fn weights_file(module: &str) -> String {
        format!("{module}.weights.bin")
    }
}

const COMMENT_MACRO: &str = "__blind_comment";

/// A `// text` line in the generated code (emitted as a marker macro, rewritten after
/// formatting).
fn comment(text: &str) -> TokenStream {
    let clean: String = text
        .chars()
        .map(|c| {
            if c == '"' || c == '\\' || c.is_control() {
                '\''
            } else {
                c
            }
        })
        .collect();
    let m = format_ident!("{}", COMMENT_MACRO);
    // Short lines, so that the formatter keeps each marker on one line.
    let mut lines: Vec<String> = Vec::new();
    for word in clean.split(' ') {
        match lines.last_mut() {
            Some(l) if l.len() + word.len() < 60 => {
                l.push(' ');
                l.push_str(word);
            }
            _ => lines.push(word.to_string()),
        }
    }
    let marks = lines.iter().map(|l| quote!(#m!(#l);));
    quote!(#(#marks)*)
}

fn ty_text(t: &TensorType) -> String {
    t.to_string()
}

/// Generates the module for a graph that went through [`passes::simplify`].
pub fn generate(g: &Graph, opts: &Options) -> Result<Generated> {
    let plan = plan::plan(g);
    let mut blob = WeightBlob::default();
    let mut problems = Vec::new();
    let mut stmts: Vec<(TokenStream, Flags)> = Vec::new();
    let mut kernel_calls = 0;
    for (t, n) in g.nodes.iter().enumerate() {
        if plan.elided[t] {
            continue;
        }
        let mut cx = LowerCx::new(g, t, &plan, &mut blob);
        let call = n.op.lowering().lower(&mut cx).and_then(|c| cx.finish(c));
        match call {
            Ok(code) => {
                kernel_calls += 1;
                let ins: Vec<String> = n
                    .inputs
                    .iter()
                    .map(|i| i.and_then(|i| g.ty(i)).map_or("-".into(), ty_text))
                    .collect();
                let outs: Vec<String> = n
                    .outputs
                    .iter()
                    .map(|o| o.and_then(|o| g.ty(o)).map_or("-".into(), ty_text))
                    .collect();
                let c = comment(&format!(
                    "{} ({}): {} -> {}",
                    n.name,
                    n.op_type(),
                    ins.join(", "),
                    outs.join(", ")
                ));
                let flags = Flags {
                    inputs: cx.uses_inputs,
                    outputs: cx.uses_outputs,
                    pools: cx.pools_used.clone(),
                };
                stmts.push((quote!(#c #code), flags));
            }
            Err(e) => problems.push(NodeProblem {
                node: n.name.clone(),
                op: n.op_type().to_string(),
                msg: format!("cannot generate code: {}", e.0),
            }),
        }
    }
    if !problems.is_empty() {
        return Err(Error::Nodes {
            model: g.source.clone(),
            problems,
        });
    }
    // Graph outputs no node writes: copy them from their input or constant.
    let mut tail = Vec::new();
    let out_names = names::fields(g, &g.outputs);
    for &j in &plan.copied_outputs {
        let v = g.outputs[j];
        let f = ident(&out_names[j]);
        let src = match plan.storage[v] {
            Storage::Input(i) => {
                let fi = names::field(g, g.inputs[i], &g.inputs);
                quote!(&inputs.#fi[..])
            }
            _ => {
                let t = g.values[v].konst.as_deref().ok_or_else(|| Error::Model {
                    model: g.source.clone(),
                    msg: format!("graph output '{}' has no value", g.values[v].name),
                })?;
                let r = blob.add(t);
                let p = pool_field(r.dtype);
                let (o, l) = (lit(r.offset), lit(r.len));
                quote!(rt::arena::view(&WEIGHTS.#p[..], #o, #l))
            }
        };
        let c = comment(&format!("graph output '{}' is copied", g.values[v].name));
        tail.push(quote!(#c rt::index::copy(#src, &mut outputs.#f[..]);));
    }

    let weight_sections = blob.sections();
    let weights = blob.bytes();
    let weight_bytes = weights.len();
    let arena_bytes = plan.pools.iter().map(|(d, n)| n * d.size()).sum::<usize>();

    let items = module_items(g, opts, &plan, &weight_sections, weight_bytes, arena_bytes)?;
    let parts = run_fns(&stmts, &tail, opts.nodes_per_fn.max(1));
    let file_tokens = quote!(#items #parts);
    let file: syn::File = syn::parse2(file_tokens).map_err(|e| Error::Model {
        model: g.source.clone(),
        msg: format!("generated code does not parse (a compiler bug): {e}"),
    })?;
    let body = prettyplease::unparse(&file);
    let source = format!("{}{}", header(g, opts), rewrite_comments(&body));
    // Distinct constants that nodes read (a rewrite may leave several values with one content).
    let mut distinct = std::collections::HashSet::new();
    let mut parameter_bytes = 0;
    for n in &g.nodes {
        for &i in n.inputs.iter().flatten() {
            if let Some(t) = g.values[i].konst.as_deref()
                && distinct.insert((t.dtype(), weights::le_bytes(t)))
            {
                parameter_bytes += t.numel() * t.dtype().size();
            }
        }
    }
    let report = Report {
        arena_bytes,
        arena_lower_bound_bytes: plan.stats.lower_bound_bytes,
        arena_naive_bytes: plan.stats.naive_bytes,
        weight_bytes,
        weight_payload_bytes: blob.payload_bytes,
        parameter_bytes,
        flops: passes::flops(g),
        kernel_calls,
        lines: source.lines().count(),
        sampler: None,
        sample_flops: None,
    };
    Ok(Generated {
        source,
        weights,
        extra_files: Vec::new(),
        report,
    })
}

#[derive(Clone, Default)]
struct Flags {
    inputs: bool,
    outputs: bool,
    pools: Vec<DType>,
}

fn header(g: &Graph, opts: &Options) -> String {
    let file = std::path::Path::new(&g.source)
        .file_name()
        .map_or_else(|| g.source.clone(), |f| f.to_string_lossy().into_owned());
    format!(
        "// @generated by blind-compiler {} from {file} (opset {}). Do not edit.\n// Module `{}`: one `run` per inference; see `Inputs`, `Outputs` and `Arena`.\n\n",
        env!("CARGO_PKG_VERSION"),
        g.opset,
        opts.module
    )
}

/// Turns `__blind_comment!("text");` markers (on one line, or split over three by the
/// formatter) into `// text`, and separates top-level items by a blank line.
fn rewrite_comments(src: &str) -> String {
    let one_line = format!("{COMMENT_MACRO}!(\"");
    let open = format!("{COMMENT_MACRO}!(");
    let lines: Vec<&str> = src.lines().collect();
    let mut out = String::with_capacity(src.len());
    let mut prev = "";
    let mut i = 0;
    while i < lines.len() {
        let line = lines[i];
        let trimmed = line.trim_start();
        let indent = &line[..line.len() - trimmed.len()];
        let after_comment = prev.starts_with(COMMENT_MACRO) || prev.starts_with("//");
        let item_start = !line.starts_with(' ')
            && !line.starts_with('}')
            && !line.is_empty()
            && (prev.starts_with('}') || prev.ends_with(';'))
            && !prev.starts_with(' ')
            && !after_comment;
        if item_start {
            out.push('\n');
        }
        prev = line;
        let text = if let Some(t) = trimmed
            .strip_prefix(&one_line)
            .and_then(|r| r.strip_suffix("\");"))
        {
            Some(t.to_string())
        } else if trimmed == open && i + 2 < lines.len() && lines[i + 2].trim() == ");" {
            let t = lines[i + 1].trim();
            let t = t.strip_prefix('"').and_then(|t| t.strip_suffix('"'));
            t.map(|t| {
                i += 2;
                t.to_string()
            })
        } else {
            None
        };
        match text {
            Some(t) => {
                out.push_str(indent);
                out.push_str("// ");
                out.push_str(&t);
            }
            None => out.push_str(line),
        }
        out.push('\n');
        i += 1;
    }
    out
}

fn doc(text: &str) -> TokenStream {
    quote!(#[doc = #text])
}

/// Consts, metadata, `Inputs`, `Outputs`, `Arena`, the weight static.
fn module_items(
    g: &Graph,
    opts: &Options,
    plan: &plan::Plan,
    weight_sections: &[(DType, usize)],
    weight_bytes: usize,
    arena_bytes: usize,
) -> Result<TokenStream> {
    let flops = proc_macro2::Literal::u64_unsuffixed(passes::flops(g));
    // Every module has the const (0 for f32 ones), so that code reading it does not depend on
    // which layers a quantisation policy left int8.
    let int8_ops = {
        let ops = proc_macro2::Literal::u64_unsuffixed(passes::int8_ops(g));
        quote!(
            /// The part of `FLOPS` done in int8 GEMMs (integer multiply-adds, counted 2
            /// each); the rest is f32.
            pub const INT8_OPS: u64 = #ops;
        )
    };
    let ab = lit(arena_bytes);
    let wb = lit(weight_bytes);

    let io_struct = |list: &[ValueId], name: &str, what: &str| -> TokenStream {
        let fields = names::fields(g, list);
        let mut defs = Vec::new();
        let mut zeros = Vec::new();
        let mut consts = Vec::new();
        for (k, &v) in list.iter().enumerate() {
            let Some(ty) = g.ty(v) else { continue };
            let f = ident(&fields[k]);
            let rt_ty = rust_type(ty.dtype);
            let n = lit(ty.numel());
            let d = doc(&format!(
                " `{}`: {} `{}` (row-major, flattened).",
                g.values[v].name,
                ty.dtype,
                crate::ir::ShapeDisplay(&ty.shape)
            ));
            defs.push(quote!(#d pub #f: [#rt_ty; #n]));
            let zero = zero_of(ty.dtype);
            zeros.push(quote!(#f: [#zero; #n]));
            let cname = format_ident!("{}_SHAPE", names::upper(&fields[k]));
            let rank = lit(ty.rank());
            let dims = ty.shape.iter().map(|&d| lit(d));
            let cd = doc(&format!(" Shape of {what} `{}`.", g.values[v].name));
            consts.push(quote!(#cd pub const #cname: [usize; #rank] = [#(#dims),*];));
        }
        let sname = ident(name);
        let sd = doc(&format!(" The graph {what}s."));
        quote!(
            #(#consts)*
            #sd
            #[derive(Clone, Debug, PartialEq)]
            pub struct #sname { #(#defs),* }
            impl #sname {
                /// All elements zero.
                pub const fn zeroed() -> Self { #sname { #(#zeros),* } }
            }
            impl Default for #sname {
                fn default() -> Self { Self::zeroed() }
            }
        )
    };
    let inputs = io_struct(&g.inputs, "Inputs", "input");
    let outputs = io_struct(&g.outputs, "Outputs", "output");

    let arena_fields: Vec<TokenStream> = plan
        .pools
        .iter()
        .map(|(d, n)| {
            let f = pool_field(*d);
            let t = rust_type(*d);
            let n = lit(*n);
            quote!(#f: [#t; #n])
        })
        .collect();
    let arena_zero: Vec<TokenStream> = plan
        .pools
        .iter()
        .map(|(d, n)| {
            let f = pool_field(*d);
            let z = zero_of(*d);
            let n = lit(*n);
            quote!(#f: [#z; #n])
        })
        .collect();
    let arena_doc = doc(&format!(
        " Scratch memory of `run`: {arena_bytes} bytes, planned at compile time. Put it in a `static`, on the stack or in a linker section; its contents between calls do not matter."
    ));

    let weights = if weight_bytes == 0 {
        quote!()
    } else {
        let fields: Vec<TokenStream> = weight_sections
            .iter()
            .map(|(d, n)| {
                let f = pool_field(*d);
                let t = rust_type(*d);
                let n = lit(*n);
                quote!(#f: [#t; #n])
            })
            .collect();
        let file = Generated::weights_file(&opts.module);
        // Relative to the generated file, which works both for `include!` from `OUT_DIR` and for
        // a module file committed into a tree.
        let include = quote!(include_bytes!(#file));
        let safety = comment(
            "SAFETY: `Weights` is `repr(C)` arrays of plain numbers whose size equals the blob's (checked above); every bit pattern is valid for them (booleans are written as 0/1). The value is built at compile time, so the weights stay in read-only memory.",
        );
        quote!(
            /// The packed constants, one little-endian section per element type.
            #[repr(C, align(64))]
            struct Weights { #(#fields),* }
            const _: [(); WEIGHT_BYTES] = [(); core::mem::size_of::<Weights>()];
            #safety
            static WEIGHTS: Weights = unsafe {
                core::mem::transmute::<[u8; WEIGHT_BYTES], Weights>(*#include)
            };
        )
    };

    let meta = metadata_consts(g);
    Ok(quote!(
        use blind_runtime as rt;

        #[cfg(target_endian = "big")]
        compile_error!("the weight blob is little-endian; big-endian targets are not supported");

        /// Bytes of the static arena `run` works in.
        pub const ARENA_BYTES: usize = #ab;
        /// Bytes of the packed weights (in read-only memory).
        pub const WEIGHT_BYTES: usize = #wb;
        /// Floating-point operations per `run` (a multiply-add counts 2).
        pub const FLOPS: u64 = #flops;
        #int8_ops
        #meta
        #inputs
        #outputs
        #arena_doc
        #[repr(C, align(64))]
        pub struct Arena { #(#arena_fields),* }
        impl Arena {
            /// A zeroed arena (usable in a `static`).
            pub const fn new() -> Self { Arena { #(#arena_zero),* } }
        }
        impl Default for Arena {
            fn default() -> Self { Self::new() }
        }
        const _: [(); ARENA_BYTES] = [(); core::mem::size_of::<Arena>()];
        #weights
    ))
}

fn zero_of(d: DType) -> TokenStream {
    match d {
        DType::F32 | DType::F64 => quote!(0.0),
        DType::Bool => quote!(false),
        _ => quote!(0),
    }
}

/// The model's `metadata_props` as typed consts in `pub mod meta`: numbers → `f32` (or `usize`
/// for non-negative integers), arrays of numbers → `[f32; N]`, everything else → `&str`.
fn metadata_consts(g: &Graph) -> TokenStream {
    let mut items = Vec::new();
    let mut used: Vec<String> = Vec::new();
    for (k, v) in &g.metadata {
        let key = k.strip_prefix("blind.").unwrap_or(k);
        let mut name = names::upper(key);
        if name.is_empty() || used.contains(&name) {
            continue;
        }
        if name.starts_with(|c: char| c.is_ascii_digit()) {
            name = format!("M_{name}");
        }
        used.push(name.clone());
        let id = ident(&name);
        let d = doc(&format!(" Metadata `{k}`."));
        let v = v.trim();
        if let Some(arr) = parse_number_array(v) {
            let n = lit(arr.len());
            let vals = arr.iter().map(|&x| f32_lit(x as f32));
            items.push(quote!(#d pub const #id: [f32; #n] = [#(#vals),*];));
        } else if let Ok(u) = v.parse::<usize>() {
            let l = lit(u);
            items.push(quote!(#d pub const #id: usize = #l;));
        } else if let Some(f) = v.parse::<f64>().ok().filter(|f| f.is_finite()) {
            let l = f32_lit(f as f32);
            items.push(quote!(#d pub const #id: f32 = #l;));
        } else {
            items.push(quote!(#d pub const #id: &str = #v;));
        }
    }
    if items.is_empty() {
        return quote!();
    }
    quote!(
        /// The model's metadata (`metadata_props`), typed.
        pub mod meta {
            #(#items)*
        }
    )
}

/// `[1.0, 2, -3e-2]` → numbers; `None` for anything else (including an empty array).
fn parse_number_array(s: &str) -> Option<Vec<f64>> {
    let inner = s.strip_prefix('[')?.strip_suffix(']')?;
    let v: Option<Vec<f64>> = inner
        .split(',')
        .map(|x| x.trim().parse::<f64>().ok().filter(|f| f.is_finite()))
        .collect();
    v.filter(|v| !v.is_empty())
}

/// `run` and the part functions it calls.
fn run_fns(stmts: &[(TokenStream, Flags)], tail: &[TokenStream], per_fn: usize) -> TokenStream {
    let mut parts = Vec::new();
    let mut calls = Vec::new();
    for (k, chunk) in stmts.chunks(per_fn).enumerate() {
        let name = format_ident!("part_{}", k);
        let uses_in = chunk.iter().any(|(_, f)| f.inputs);
        let uses_out = chunk.iter().any(|(_, f)| f.outputs);
        let mut pools: Vec<DType> = chunk.iter().flat_map(|(_, f)| f.pools.clone()).collect();
        pools.sort();
        pools.dedup();
        let arena_arg = if pools.is_empty() {
            quote!(_arena)
        } else {
            quote!(arena)
        };
        let in_arg = if uses_in {
            quote!(inputs)
        } else {
            quote!(_inputs)
        };
        let out_arg = if uses_out {
            quote!(outputs)
        } else {
            quote!(_outputs)
        };
        let destructure = if pools.is_empty() {
            quote!()
        } else {
            let binds = pools.iter().map(|d| {
                let f = pool_field(*d);
                let v = pool_var(*d);
                quote!(#f: #v)
            });
            quote!(let Arena { #(#binds),* , .. } = arena;)
        };
        let body = chunk.iter().map(|(s, _)| s);
        let first = k * per_fn;
        let d = doc(&format!(
            " Kernel calls {} to {} of `run`.",
            first,
            first + chunk.len() - 1
        ));
        parts.push(quote!(
            #d
            #[inline(never)]
            fn #name(#arena_arg: &mut Arena, #in_arg: &Inputs, #out_arg: &mut Outputs) {
                #destructure
                #(#body)*
            }
        ));
        calls.push(quote!(#name(arena, inputs, outputs);));
    }
    let tail_uses_inputs = !tail.is_empty();
    let (arena_p, in_p, out_p) = if calls.is_empty() {
        (
            quote!(_arena),
            if tail_uses_inputs {
                quote!(inputs)
            } else {
                quote!(_inputs)
            },
            if tail.is_empty() {
                quote!(_outputs)
            } else {
                quote!(outputs)
            },
        )
    } else {
        (quote!(arena), quote!(inputs), quote!(outputs))
    };
    quote!(
        /// Runs the graph once: reads `inputs`, writes every field of `outputs`. Allocates
        /// nothing, spawns nothing, and gives bit-identical results for identical inputs.
        pub fn run(#arena_p: &mut Arena, #in_p: &Inputs, #out_p: &mut Outputs) {
            #(#calls)*
            #(#tail)*
        }
        #(#parts)*
    )
}
