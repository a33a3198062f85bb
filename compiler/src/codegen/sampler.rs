//! The rectified-flow sampler: for a flow head (metadata `blind.euler_steps`, inputs `tokens`,
//! `x_t`, `t`, output `velocity` shaped like `x_t`) the module also gets
//! `sample(arena, tokens, bases, out)`, which integrates `x` from the bases over `t = 0 → 1` in
//! `EULER_STEPS` Euler steps: `x += EULER_DT[i] · velocity(x, EULER_TIMES[i])`. The times are
//! the [`EulerGrid`] of the metadata `blind.euler_schedule`: `uniform` (the default,
//! `t_i = i / N`) or `power:P` (`t_i = 1 − (1 − i/N)^P`, steps shrinking towards `t = 1`).
//!
//! The graph is split by [`passes::hoist`] at `tokens`: what depends only on the tokens (the
//! cross-attention keys and values) is the `prelude` module, run once per `sample`; the rest is
//! the `step` module, run per Euler step. `run` keeps the graph's meaning (one velocity
//! evaluation: prelude, then step) and its `Inputs` / `Outputs`.
//!
//! The step is split once more at `t` when its time-only part (the shipped head's sinusoidal
//! features and time MLP) computes each candidate's rows from that candidate's time alone: the
//! part infers with `t` shaped `[1]` to its shapes with a leading 1, and the reference
//! interpreter on distinct times gives each row bit for bit what it gives on that time alone.
//! Then that part is the `time` module, compiled for one candidate (`t` shaped `[1]`). Every candidate of a `sample` step shares the time, so `sample` runs it once per step
//! and copies its rows to all candidates, where the graph computes it `K` times; `run` (times
//! per candidate) runs it once per candidate. Rows of every kernel are computed independently
//! of the row count, so both give the bits the unsplit step gives.

use proc_macro2::TokenStream;
use quote::quote;

use super::lower::{ident, lit};
use super::{Generated, Options, Report, SampleFlops, names};
use crate::error::{Error, Result};
use crate::interp::Interpreter;
use crate::ir::{DType, Graph, Tensor, TensorType, ValueId};
use crate::passes::{self, hoist};

/// The conditioning input, the state, the time and the velocity of the flow contract.
const TOKENS: &str = "tokens";
const STATE: &str = "x_t";
const TIME: &str = "t";
const VELOCITY: &str = "velocity";

/// How the Euler steps divide `t = 0 → 1` (metadata `blind.euler_schedule`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Schedule {
    /// `t_i = i / N`.
    Uniform,
    /// `t_i = 1 − (1 − i/N)^P`: `P > 1` takes long steps near the base and short ones near
    /// the data (for the shipped flow head, `power:2` spreads the candidates as 40 uniform
    /// steps do; see `models/README.md`).
    Power(f64),
}

impl Schedule {
    /// Parses `uniform` or `power:P` (`0 < P ≤ 16`; `power:1` is `uniform`).
    pub fn parse(s: &str) -> Option<Schedule> {
        let s = s.trim();
        if s == "uniform" {
            return Some(Schedule::Uniform);
        }
        let p: f64 = s.strip_prefix("power:")?.trim().parse().ok()?;
        if !(p > 0.0 && p <= 16.0) {
            return None;
        }
        Some(if p == 1.0 {
            Schedule::Uniform
        } else {
            Schedule::Power(p)
        })
    }
}

/// The sampler's Euler steps: step `i` evaluates the velocity at `times[i]` and advances `x`
/// by `dts[i]` times it; the `dts` add up to 1 (in exact arithmetic).
#[derive(Clone, Debug, PartialEq)]
pub struct EulerGrid {
    times: Vec<f32>,
    dts: Vec<f32>,
}

impl EulerGrid {
    /// `steps` steps of `schedule` (at least one: 0 is taken as 1). Uniform: `t_i = i as f32 / N as f32` and `dt = 1 / N` in
    /// f32, as a loop would compute them; otherwise each time and step computed in f64 and
    /// rounded once.
    pub fn new(steps: usize, schedule: Schedule) -> EulerGrid {
        let n = steps.max(1);
        match schedule {
            Schedule::Uniform => EulerGrid {
                times: (0..n).map(|i| i as f32 / n as f32).collect(),
                dts: vec![1.0 / n as f32; n],
            },
            Schedule::Power(p) => {
                let t = |i: usize| 1.0 - (1.0 - i as f64 / n as f64).powf(p);
                EulerGrid {
                    times: (0..n).map(|i| t(i) as f32).collect(),
                    dts: (0..n).map(|i| (t(i + 1) - t(i)) as f32).collect(),
                }
            }
        }
    }

    pub fn steps(&self) -> usize {
        self.times.len()
    }

    /// The times at which the steps evaluate the velocity.
    pub fn times(&self) -> &[f32] {
        &self.times
    }

    /// The step sizes, as many as [`EulerGrid::times`].
    pub fn dts(&self) -> &[f32] {
        &self.dts
    }
}

impl std::fmt::Display for EulerGrid {
    /// `10 Euler steps at t = 0, 0.19, 0.36, …, 0.99`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let t: Vec<String> = self.times.iter().map(|t| format!("{t:.3}")).collect();
        let t: Vec<&str> = t
            .iter()
            .map(|s| s.trim_end_matches('0').trim_end_matches('.'))
            .collect();
        let shown = match t.as_slice() {
            [a, b, c, _, .., last] => format!("{a}, {b}, {c}, …, {last}"),
            all => all.join(", "),
        };
        write!(f, "{} Euler steps at t = {shown}", self.steps())
    }
}

/// The Euler grid when `g` is a flow head this generator knows (see the module docs):
/// [`euler_steps`] steps of the metadata's `blind.euler_schedule` (uniform without it).
pub fn euler_grid(g: &Graph) -> Result<Option<EulerGrid>> {
    let Some(steps) = euler_steps(g)? else {
        return Ok(None);
    };
    let schedule = match g.meta("blind.euler_schedule") {
        None => Schedule::Uniform,
        Some(raw) => Schedule::parse(raw).ok_or_else(|| Error::Model {
            model: g.source.clone(),
            msg: format!(
                "flow sampler (metadata 'blind.euler_schedule' = '{raw}'): expected 'uniform' \
                 or 'power:P' with 0 < P <= 16"
            ),
        })?,
    };
    Ok(Some(EulerGrid::new(steps, schedule)))
}

/// The Euler step count when `g` is a flow head this generator knows (see the module docs);
/// `Ok(None)` for any other graph; an error when the metadata is there but the graph does not
/// fit the contract.
pub fn euler_steps(g: &Graph) -> Result<Option<usize>> {
    let Some(raw) = g.meta("blind.euler_steps") else {
        return Ok(None);
    };
    let bad = |msg: String| Error::Model {
        model: g.source.clone(),
        msg: format!("flow sampler (metadata 'blind.euler_steps' = '{raw}'): {msg}"),
    };
    let steps: usize = raw
        .trim()
        .parse()
        .ok()
        .filter(|&s| (1..=1000).contains(&s))
        .ok_or_else(|| bad("not a step count in 1..=1000".into()))?;
    let input = |name: &str| {
        named(g, &g.inputs, name)
            .and_then(|i| g.ty(i).cloned())
            .ok_or_else(|| bad(format!("the graph has no input '{name}'")))
    };
    let (x, t) = (input(STATE)?, input(TIME)?);
    input(TOKENS)?;
    let v = named(g, &g.outputs, VELOCITY)
        .and_then(|o| g.ty(o).cloned())
        .ok_or_else(|| bad(format!("the graph has no output '{VELOCITY}'")))?;
    if g.inputs.len() != 3 || g.outputs.len() != 1 {
        return Err(bad(format!(
            "expected exactly the inputs {TOKENS}, {STATE}, {TIME} and the output {VELOCITY}"
        )));
    }
    if x.dtype != DType::F32
        || v != x
        || t.dtype != DType::F32
        || t.shape.first() != x.shape.first()
    {
        return Err(bad(format!(
            "'{VELOCITY}' {v} must be f32 shaped like '{STATE}' {x}, and '{TIME}' {t} f32 [{}]",
            x.shape.first().copied().unwrap_or(0)
        )));
    }
    Ok(Some(steps))
}

/// `///` lines of `text` (one per line of it).
fn doc(text: &str) -> TokenStream {
    let lines = text.lines().map(|l| format!(" {}", l.trim()));
    quote!(#(#[doc = #lines])*)
}

/// The value of `list` (graph inputs or outputs) named `name`.
fn named(g: &Graph, list: &[ValueId], name: &str) -> Option<ValueId> {
    list.iter().copied().find(|&i| g.values[i].name == name)
}

/// The type of the value of `list` named `name`.
fn ty_named<'g>(g: &'g Graph, list: &[ValueId], name: &str) -> Option<&'g TensorType> {
    named(g, list, name).and_then(|v| g.ty(v))
}

fn find(g: &Graph, list: &[ValueId], name: &str) -> Result<proc_macro2::Ident> {
    let v = named(g, list, name).ok_or_else(|| Error::Model {
        model: g.source.clone(),
        msg: format!("flow sampler: no value '{name}' after hoisting (a compiler bug)"),
    })?;
    Ok(names::field(g, v, list))
}

/// The part of a step that depends only on the time, split off by [`time_part`].
struct TimePart {
    /// The nodes that read only `t` (and constants), with `t` shaped `[1]`: one candidate's
    /// time values, the outputs `time_0`, `time_1`, ….
    one: Graph,
    /// The rest of the step: its inputs are the step's other inputs, then the time values for
    /// all candidates (leading dimension `candidates`).
    step: Graph,
    /// The leading dimension of `t`.
    candidates: usize,
}

/// Splits the step at `t` when the time-only part computes each candidate's rows from that
/// candidate's time alone, so that one evaluation at `t = [tᵢ]` copied to every candidate is
/// what the whole step computes when all candidates share the time (as in `sample`): the part
/// must infer with `t` shaped `[1]` to the same shapes with a leading 1, and the reference
/// interpreter on distinct times must give each row bit for bit what it gives on that time
/// alone. `None` when any of that fails (the step then computes the time part itself).
fn time_part(step: &Graph) -> Result<Option<TimePart>> {
    let Some(split) = hoist::split(step, &[TIME], "time")? else {
        return Ok(None);
    };
    let batch = &split.prelude;
    let Some(&t) = batch.inputs.first() else {
        return Ok(None);
    };
    let candidates = match batch.ty(t).map(|ty| ty.shape.as_slice()) {
        Some(&[k]) if k > 1 => k,
        _ => return Ok(None),
    };
    let mut one = batch.clone();
    one.values[t].ty = TensorType::new(DType::F32, vec![1]).ok();
    if passes::infer_and_fold(&mut one).is_err() {
        return Ok(None);
    }
    let rows =
        batch
            .outputs
            .iter()
            .zip(&one.outputs)
            .all(|(&b, &o)| match (batch.ty(b), one.ty(o)) {
                (Some(b), Some(o)) => {
                    b.dtype == o.dtype
                        && b.shape.first() == Some(&candidates)
                        && o.shape.first() == Some(&1)
                        && b.shape.get(1..) == o.shape.get(1..)
                        && o.numel() > 0
                }
                _ => false,
            });
    if !rows || !rows_independent(batch, &one, candidates) {
        return Ok(None);
    }
    Ok(Some(TimePart {
        one,
        step: split.step,
        candidates,
    }))
}

/// Whether row `i` of every output of `batch` (`t` shaped `[k]`) is, bit for bit, what `one`
/// (`t` shaped `[1]`) gives for `t[i]` alone, on `k` distinct times in the reference
/// interpreter. An evaluation error counts as no.
fn rows_independent(batch: &Graph, one: &Graph, k: usize) -> bool {
    let times: Vec<f32> = (0..k).map(|i| (i as f32 + 0.5) / k as f32).collect();
    let eval = |interp: &Interpreter, t: Vec<f32>| -> Option<Vec<Vec<u8>>> {
        let n = t.len();
        let input = Tensor::from_vec(vec![n], t).ok()?;
        let outs = interp.run(&[input]).ok()?;
        Some(outs.iter().map(|o| o.data().to_le_bytes()).collect())
    };
    let (Ok(batch), Ok(one)) = (Interpreter::new(batch), Interpreter::new(one)) else {
        return false;
    };
    let Some(all) = eval(&batch, times.clone()) else {
        return false;
    };
    times.iter().enumerate().all(|(i, &t)| {
        eval(&one, vec![t]).is_some_and(|rows| {
            rows.len() == all.len()
                && rows.iter().zip(&all).all(|(row, whole)| {
                    let n = row.len();
                    whole.len() == n * k && whole.get(i * n..(i + 1) * n) == Some(row.as_slice())
                })
        })
    })
}

/// Generates the module with the sampler for a flow head (`grid` from [`euler_grid`]). Falls
/// back to the plain module when nothing depends on the tokens alone.
pub fn generate(g: &Graph, module: &str, grid: &EulerGrid) -> Result<Generated> {
    let steps = grid.steps();
    let Some(split) = hoist::split(g, &[TOKENS], "hoisted")? else {
        return super::generate(g, &Options::new(module));
    };
    let time = time_part(&split.step)?;
    let (p, s) = (
        &split.prelude,
        time.as_ref().map_or(&split.step, |tp| &tp.step),
    );
    let pre = super::generate(p, &Options::new(module))?;
    let step_module = format!("{module}_step");
    let step = super::generate(s, &Options::new(&step_module))?;
    let time_module = format!("{module}_time");
    let time_gen = match &time {
        Some(tp) => Some(super::generate(&tp.one, &Options::new(&time_module))?),
        None => None,
    };

    let hoisted: Vec<TokenStream> = (0..split.hoisted)
        .map(|k| {
            let f = ident(&format!("hoisted_{k}"));
            quote!(arena.step_inputs.#f = arena.hoisted.#f;)
        })
        .collect();
    let tokens = find(g, &g.inputs, TOKENS)?;
    let x_t = find(g, &g.inputs, STATE)?;
    let t = find(g, &g.inputs, TIME)?;
    let step_x = find(s, &s.inputs, STATE)?;
    let velocity = find(s, &s.outputs, VELOCITY)?;
    let numel =
        |g: &Graph, list: &[ValueId], name: &str| ty_named(g, list, name).map_or(0, |t| t.numel());
    let (nx, nt, ntok) = (
        lit(numel(g, &g.inputs, STATE)),
        lit(numel(g, &g.inputs, TIME)),
        lit(numel(g, &g.inputs, TOKENS)),
    );
    let steps_l = lit(steps);
    let steps_u64 = proc_macro2::Literal::u64_suffixed(steps as u64);
    let times = grid.times.iter().map(|&t| super::lower::f32_lit(t));
    let dts = grid.dts.iter().map(|&d| super::lower::f32_lit(d));
    let shape_of = |g: &Graph, list: &[ValueId], name: &str| {
        named(g, list, name).map(|v| ident(&format!("{}_SHAPE", names::upper(&g.values[v].name))))
    };
    let mut shapes: Vec<TokenStream> = [
        shape_of(s, &s.inputs, STATE),
        shape_of(s, &s.outputs, VELOCITY),
    ]
    .into_iter()
    .flatten()
    .map(|c| quote!(pub use step::#c;))
    .collect();
    // With a time part the step has no input `t`: its shape is the graph's.
    match (&time, shape_of(g, &g.inputs, TIME)) {
        (None, Some(c)) => shapes.insert(1, quote!(pub use step::#c;)),
        (Some(_), Some(c)) => {
            let dims = ty_named(g, &g.inputs, TIME).map_or(Vec::new(), |t| t.shape.clone());
            let rank = lit(dims.len());
            let dims = dims.into_iter().map(lit);
            shapes.insert(
                1,
                quote! {
                    /// Shape of input `t`.
                    pub const #c: [usize; #rank] = [#(#dims),*];
                },
            );
        }
        (_, None) => {}
    }
    let tok_shape = shape_of(p, &p.inputs, TOKENS).map(|c| quote!(pub use prelude::#c;));

    // What the Euler loop and `run` do with the time: write it into the step's input, or run
    // the time part once per time and copy its rows to the candidates.
    let (time_arena, time_arena_new, run_time, step_time, time_flops, time_i8, time_weights) =
        match &time {
            None => {
                let st = find(s, &s.inputs, TIME)?;
                (
                    quote!(),
                    quote!(),
                    quote!(arena.step_inputs.#st = inputs.#t;),
                    quote!(arena.step_inputs.#st = [t; #nt];),
                    quote!(0),
                    0,
                    quote!(),
                )
            }
            Some(tp) => {
                let one = &tp.one;
                let tt = find(one, &one.inputs, TIME)?;
                let mut rows = Vec::new();
                let mut fill = Vec::new();
                for &o in &one.outputs {
                    let name = &one.values[o].name;
                    let of = find(one, &one.outputs, name)?;
                    let sf = find(s, &s.inputs, name)?;
                    let n = lit(one.ty(o).map_or(0, |t| t.numel()));
                    rows.push(quote! {
                        if let Some(row) = arena.step_inputs.#sf.chunks_exact_mut(#n).nth(k) {
                            row.copy_from_slice(&arena.time_outputs.#of);
                        }
                    });
                    fill.push(quote! {
                        for row in arena.step_inputs.#sf.chunks_exact_mut(#n) {
                            row.copy_from_slice(&arena.time_outputs.#of);
                        }
                    });
                }
                let k_u64 = proc_macro2::Literal::u64_suffixed(tp.candidates as u64);
                (
                    quote! {
                        time_inputs: time::Inputs,
                        time: time::Arena,
                        time_outputs: time::Outputs,
                    },
                    quote! {
                        time_inputs: time::Inputs::zeroed(),
                        time: time::Arena::new(),
                        time_outputs: time::Outputs::zeroed(),
                    },
                    quote! {
                        for (k, &t) in inputs.#t.iter().enumerate() {
                            arena.time_inputs.#tt = [t];
                            time::run(&mut arena.time, &arena.time_inputs, &mut arena.time_outputs);
                            #(#rows)*
                        }
                    },
                    quote! {
                        arena.time_inputs.#tt = [t];
                        time::run(&mut arena.time, &arena.time_inputs, &mut arena.time_outputs);
                        #(#fill)*
                    },
                    quote!(#k_u64 * time::FLOPS),
                    passes::int8_ops(one),
                    quote!(+ time::WEIGHT_BYTES),
                )
            }
        };

    // The integer share of `FLOPS` and `SAMPLE_FLOPS` (as in the parts; 0 for f32 modules).
    let (pre_i8, step_i8) = (passes::int8_ops(p), passes::int8_ops(s));
    let k = time.as_ref().map_or(0, |tp| tp.candidates as u64);
    let int8_ops = {
        let run_i8 = proc_macro2::Literal::u64_unsuffixed(pre_i8 + step_i8 + k * time_i8);
        let sample_i8 =
            proc_macro2::Literal::u64_unsuffixed(pre_i8 + steps as u64 * (step_i8 + time_i8));
        quote! {
            /// The part of `FLOPS` done in int8 GEMMs (integer multiply-adds, counted 2 each).
            pub const INT8_OPS: u64 = #run_i8;

            /// The part of `SAMPLE_FLOPS` done in int8 GEMMs.
            pub const SAMPLE_INT8_OPS: u64 = #sample_i8;
        }
    };
    let (sample_flops, parts_doc) = if time.is_some() {
        (
            quote!(prelude::FLOPS + #steps_u64 * (time::FLOPS + step::FLOPS)),
            "the prelude once, the time part and the\nstep per Euler step",
        )
    } else {
        (
            quote!(prelude::FLOPS + #steps_u64 * step::FLOPS),
            "the prelude once, the step per Euler step",
        )
    };
    let sample_flops_doc = doc(&format!(
        "Floating-point operations per `sample`: {parts_doc}."
    ));
    let (flops_doc, sample_doc) = if time.is_some() {
        (
            "Floating-point operations per `run` (prelude, the time part per candidate, step).",
            "Integrates every candidate from `bases` (`x` at `t = 0`) to `t = 1` in\n\
             [`EULER_STEPS`] Euler steps, `x += EULER_DT[i] · velocity(x, EULER_TIMES[i])`, and\n\
             writes the result to `out`. The token-only part runs once, the time-only part once\n\
             per step for all candidates.",
        )
    } else {
        (
            "Floating-point operations per `run` (prelude and one step).",
            "Integrates every candidate from `bases` (`x` at `t = 0`) to `t = 1` in\n\
             [`EULER_STEPS`] Euler steps, `x += EULER_DT[i] · velocity(x, EULER_TIMES[i])`, and\n\
             writes the result to `out`. The token-only part runs once.",
        )
    };
    let (flops_doc, sample_doc) = (doc(flops_doc), doc(sample_doc));
    let wrapper = quote! {
        pub use step::{meta, Outputs};
        #(#shapes)*
        #tok_shape

        /// Euler steps of [`sample`].
        pub const EULER_STEPS: usize = #steps_l;

        /// The time at which step `i` of [`sample`] evaluates the velocity.
        pub const EULER_TIMES: [f32; #steps_l] = [#(#times),*];

        /// The size of step `i` of [`sample`] (the steps add up to 1).
        pub const EULER_DT: [f32; #steps_l] = [#(#dts),*];

        /// Bytes of the static arena `run` and `sample` work in (every part's arena and the
        /// values passed between them).
        pub const ARENA_BYTES: usize = core::mem::size_of::<Arena>();

        /// Bytes of the packed weights (in read-only memory), every part.
        pub const WEIGHT_BYTES: usize = prelude::WEIGHT_BYTES + step::WEIGHT_BYTES #time_weights;

        #flops_doc
        pub const FLOPS: u64 = prelude::FLOPS + #time_flops + step::FLOPS;

        #sample_flops_doc
        pub const SAMPLE_FLOPS: u64 = #sample_flops;

        #int8_ops

        /// The graph's inputs: the conditioning tokens, the state `x_t` and the time `t`.
        #[derive(Clone, Debug, PartialEq)]
        pub struct Inputs {
            pub #tokens: [f32; #ntok],
            pub #x_t: [f32; #nx],
            pub #t: [f32; #nt],
        }

        impl Inputs {
            pub const fn zeroed() -> Self {
                Inputs { #tokens: [0.0; #ntok], #x_t: [0.0; #nx], #t: [0.0; #nt] }
            }
        }

        impl Default for Inputs {
            fn default() -> Self {
                Self::zeroed()
            }
        }

        /// Scratch memory of `run` and `sample`. Put it in a `static`, on the stack or in a
        /// linker section; its contents between calls do not matter.
        pub struct Arena {
            tokens: prelude::Inputs,
            prelude: prelude::Arena,
            hoisted: prelude::Outputs,
            #time_arena
            step_inputs: step::Inputs,
            step: step::Arena,
            step_outputs: step::Outputs,
        }

        impl Arena {
            /// A zeroed arena (usable in a `static`).
            pub const fn new() -> Self {
                Arena {
                    tokens: prelude::Inputs::zeroed(),
                    prelude: prelude::Arena::new(),
                    hoisted: prelude::Outputs::zeroed(),
                    #time_arena_new
                    step_inputs: step::Inputs::zeroed(),
                    step: step::Arena::new(),
                    step_outputs: step::Outputs::zeroed(),
                }
            }
        }

        impl Default for Arena {
            fn default() -> Self {
                Self::new()
            }
        }

        /// The token-only part: computes the hoisted values into the arena.
        fn run_prelude(arena: &mut Arena, tokens: &[f32; #ntok]) {
            arena.tokens.#tokens = *tokens;
            prelude::run(&mut arena.prelude, &arena.tokens, &mut arena.hoisted);
            #(#hoisted)*
        }

        /// One velocity evaluation, as the graph defines it.
        pub fn run(arena: &mut Arena, inputs: &Inputs, outputs: &mut Outputs) {
            run_prelude(arena, &inputs.#tokens);
            arena.step_inputs.#step_x = inputs.#x_t;
            #run_time
            step::run(&mut arena.step, &arena.step_inputs, outputs);
        }

        #sample_doc
        pub fn sample(arena: &mut Arena, tokens: &[f32; #ntok], bases: &[f32; #nx], out: &mut [f32; #nx]) {
            run_prelude(arena, tokens);
            arena.step_inputs.#step_x = *bases;
            for (&t, &dt) in EULER_TIMES.iter().zip(EULER_DT.iter()) {
                #step_time
                step::run(&mut arena.step, &arena.step_inputs, &mut arena.step_outputs);
                for (x, v) in arena.step_inputs.#step_x.iter_mut().zip(arena.step_outputs.#velocity.iter()) {
                    *x += dt * *v;
                }
            }
            *out = arena.step_inputs.#step_x;
        }
    };
    let file: syn::File = syn::parse2(wrapper).map_err(|e| Error::Model {
        model: g.source.clone(),
        msg: format!("generated sampler does not parse (a compiler bug): {e}"),
    })?;
    let body = prettyplease::unparse(&file);
    let file_name = std::path::Path::new(&g.source)
        .file_name()
        .map_or_else(|| g.source.clone(), |f| f.to_string_lossy().into_owned());
    let parts = if time.is_some() {
        "the token-only part (`prelude`) once, the time-only\n\
         // part (`time`) once per step for every candidate and the rest (`step`) per step."
    } else {
        "the token-only part (`prelude`) once and the rest (`step`) per step."
    };
    let time_source = time_gen.as_ref().map_or(String::new(), |t| {
        format!(
            "/// The part of the graph that depends only on the time, for one candidate.\n\
             pub mod time {{\n{}\n}}\n\n",
            t.source
        )
    });
    let source = format!(
        "// @generated by blind-compiler {} from {file_name} (opset {}). Do not edit.\n\
         // Module `{module}`: a rectified-flow head. `run` evaluates the velocity once; `sample`\n\
         // runs {steps} Euler steps, {parts}\n\n\
         {body}\n\
         /// The part of the graph that depends only on the tokens.\n\
         pub mod prelude {{\n{}\n}}\n\n\
         {time_source}\
         /// The part of the graph run per Euler step.\n\
         pub mod step {{\n{}\n}}\n",
        env!("CARGO_PKG_VERSION"),
        g.opset,
        pre.source,
        step.source,
    );
    let (a, b) = (&pre.report, &step.report);
    let zero = Report::default();
    let c = time_gen.as_ref().map_or(&zero, |t| &t.report);
    let report = Report {
        arena_bytes: a.arena_bytes + b.arena_bytes + c.arena_bytes,
        arena_lower_bound_bytes: a.arena_lower_bound_bytes
            + b.arena_lower_bound_bytes
            + c.arena_lower_bound_bytes,
        arena_naive_bytes: a.arena_naive_bytes + b.arena_naive_bytes + c.arena_naive_bytes,
        weight_bytes: a.weight_bytes + b.weight_bytes + c.weight_bytes,
        weight_payload_bytes: a.weight_payload_bytes
            + b.weight_payload_bytes
            + c.weight_payload_bytes,
        parameter_bytes: a.parameter_bytes + b.parameter_bytes + c.parameter_bytes,
        flops: a.flops + b.flops + k * c.flops,
        kernel_calls: a.kernel_calls + b.kernel_calls + c.kernel_calls,
        lines: source.lines().count(),
        sampler: Some(grid.to_string()),
        sample_flops: Some(SampleFlops {
            prelude: a.flops,
            time: c.flops,
            step: b.flops,
            steps: steps as u64,
        }),
    };
    let mut extra_files = vec![(Generated::weights_file(&step_module), step.weights)];
    if let Some(t) = time_gen {
        extra_files.push((Generated::weights_file(&time_module), t.weights));
    }
    Ok(Generated {
        source,
        weights: pre.weights,
        extra_files,
        report,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::Op;

    /// `velocity = x_t + f(t)` over 4 candidates, `f` = `sin`, or with `mix` a cumulative sum
    /// over the candidates (each row reads the earlier rows' times).
    fn step_graph(mix: bool) -> Graph {
        let mut g = Graph::default();
        let f = |d: Vec<usize>| TensorType::new(DType::F32, d).ok();
        let x = g.add_value(STATE.into(), f(vec![4]));
        let t = g.add_value(TIME.into(), f(vec![4]));
        g.inputs = vec![x, t];
        let v = if mix {
            let axis = g.add_value("axis".into(), TensorType::new(DType::I64, vec![]).ok());
            g.values[axis].konst = Some(std::sync::Arc::new(Tensor::scalar(0i64)));
            let op = crate::ops::cumsum::CumSum {
                exclusive: false,
                reverse: false,
            };
            g.push_node("mix", Op::CumSum(op), vec![Some(t), Some(axis)], 1)[0]
        } else {
            g.push_node("sin", Op::Sin(crate::ops::sin::Sin), vec![Some(t)], 1)[0]
        };
        let y = g.push_node(
            "add",
            Op::Add(crate::ops::add::Add),
            vec![Some(x), Some(v)],
            1,
        )[0];
        g.values[y].name = VELOCITY.into();
        g.outputs = vec![y];
        passes::simplify(&mut g).unwrap();
        g
    }

    #[test]
    fn a_row_wise_time_part_runs_for_one_candidate() {
        let tp = time_part(&step_graph(false)).unwrap().unwrap();
        assert_eq!(tp.candidates, 4);
        let shape = |g: &Graph, v: ValueId| g.ty(v).unwrap().shape.clone();
        assert_eq!(shape(&tp.one, tp.one.inputs[0]), [1]);
        assert_eq!(shape(&tp.one, tp.one.outputs[0]), [1]);
        assert_eq!(tp.one.values[tp.one.outputs[0]].name, "time_0");
        let inputs: Vec<&str> = tp
            .step
            .inputs
            .iter()
            .map(|&i| tp.step.values[i].name.as_str())
            .collect();
        assert_eq!(inputs, [STATE, "time_0"]);
        assert_eq!(shape(&tp.step, tp.step.inputs[1]), [4]);
    }

    #[test]
    fn a_time_part_that_mixes_candidates_stays_in_the_step() {
        // Shapes infer at t = [1] as at t = [4]; only the evaluation shows that row i reads
        // the times of rows 0..i.
        let g = step_graph(true);
        assert!(hoist::split(&g, &[TIME], "time").unwrap().is_some());
        assert!(time_part(&g).unwrap().is_none());
    }

    #[test]
    fn schedules_parse() {
        for (raw, want) in [
            ("uniform", Some(Schedule::Uniform)),
            (" power:2 ", Some(Schedule::Power(2.0))),
            ("power:1.5", Some(Schedule::Power(1.5))),
            ("power:1", Some(Schedule::Uniform)),
            ("power:16", Some(Schedule::Power(16.0))),
            ("power:0", None),
            ("power:-1", None),
            ("power:17", None),
            ("power:NaN", None),
            ("power:inf", None),
            ("power:", None),
            ("linear", None),
            ("", None),
        ] {
            assert_eq!(Schedule::parse(raw), want, "{raw:?}");
        }
    }

    #[test]
    fn grids_read_as_words() {
        for (grid, want) in [
            (
                EulerGrid::new(10, Schedule::Power(2.0)),
                "10 Euler steps at t = 0, 0.19, 0.36, …, 0.99",
            ),
            (
                EulerGrid::new(10, Schedule::Uniform),
                "10 Euler steps at t = 0, 0.1, 0.2, …, 0.9",
            ),
            (
                EulerGrid::new(3, Schedule::Uniform),
                "3 Euler steps at t = 0, 0.333, 0.667",
            ),
        ] {
            assert_eq!(grid.to_string(), want);
        }
    }

    #[test]
    fn uniform_grid_is_the_plain_loop() {
        let g = EulerGrid::new(10, Schedule::Uniform);
        for (i, (&t, &dt)) in g.times.iter().zip(&g.dts).enumerate() {
            assert_eq!(t.to_bits(), (i as f32 / 10.0).to_bits());
            assert_eq!(dt.to_bits(), 0.1f32.to_bits());
        }
        assert_eq!(g.steps(), 10);
    }

    #[test]
    fn power_grid_shrinks_towards_one_and_sums_to_one() {
        let g = EulerGrid::new(10, Schedule::Power(2.0));
        let want = [0.0, 0.19, 0.36, 0.51, 0.64, 0.75, 0.84, 0.91, 0.96, 0.99];
        for (&t, w) in g.times.iter().zip(want) {
            assert!((t - w).abs() < 1e-6, "{t} vs {w}");
        }
        for w in g.dts.windows(2) {
            assert!(w[0] > w[1] && w[1] > 0.0, "{:?}", g.dts);
        }
        for (i, &dt) in g.dts.iter().enumerate() {
            let next = g.times.get(i + 1).copied().unwrap_or(1.0);
            assert!((g.times[i] + dt - next).abs() < 1e-6);
        }
        let sum: f64 = g.dts.iter().map(|&d| f64::from(d)).sum();
        assert!((sum - 1.0).abs() < 1e-6, "{sum}");
    }

    /// The schedule comes from the graph's metadata; a bad value names the model, the key and
    /// the value.
    #[test]
    fn the_grid_follows_the_metadata() {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/blind/flow_head.onnx");
        let mut g = crate::import::load(&path, &Default::default()).unwrap();
        crate::passes::optimize(&mut g).unwrap();
        g.metadata.retain(|(k, _)| k != "blind.euler_schedule");
        let grid = euler_grid(&g).unwrap().unwrap();
        assert_eq!(grid, EulerGrid::new(10, Schedule::Uniform));
        g.metadata
            .push(("blind.euler_schedule".into(), "power:2".into()));
        let grid = euler_grid(&g).unwrap().unwrap();
        assert_eq!(grid, EulerGrid::new(10, Schedule::Power(2.0)));
        g.metadata.retain(|(k, _)| k != "blind.euler_schedule");
        g.metadata
            .push(("blind.euler_schedule".into(), "cosine".into()));
        let err = euler_grid(&g).unwrap_err().to_string();
        for part in [
            "flow_head.onnx",
            "blind.euler_schedule",
            "'cosine'",
            "power:P",
        ] {
            assert!(err.contains(part), "{err}");
        }
    }
}
