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

use proc_macro2::TokenStream;
use quote::quote;

use super::lower::{ident, lit};
use super::{Generated, Options, Report, names};
use crate::error::{Error, Result};
use crate::ir::{DType, Graph, ValueId};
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
        g.inputs
            .iter()
            .copied()
            .find(|&i| g.values[i].name == name)
            .and_then(|i| g.ty(i).cloned())
            .ok_or_else(|| bad(format!("the graph has no input '{name}'")))
    };
    let (x, t) = (input(STATE)?, input(TIME)?);
    input(TOKENS)?;
    let v = g
        .outputs
        .iter()
        .copied()
        .find(|&o| g.values[o].name == VELOCITY)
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

fn find(g: &Graph, list: &[ValueId], name: &str) -> Result<proc_macro2::Ident> {
    let v = list
        .iter()
        .copied()
        .find(|&i| g.values[i].name == name)
        .ok_or_else(|| Error::Model {
            model: g.source.clone(),
            msg: format!("flow sampler: no value '{name}' after hoisting (a compiler bug)"),
        })?;
    Ok(names::field(g, v, list))
}

/// Generates the module with the sampler for a flow head (`grid` from [`euler_grid`]). Falls
/// back to the plain module when nothing depends on the tokens alone.
pub fn generate(g: &Graph, module: &str, grid: &EulerGrid) -> Result<Generated> {
    let steps = grid.steps();
    let Some(split) = hoist::split(g, &[TOKENS])? else {
        return super::generate(g, &Options::new(module));
    };
    let pre = super::generate(&split.prelude, &Options::new(module))?;
    let step_module = format!("{module}_step");
    let step = super::generate(&split.step, &Options::new(&step_module))?;

    let (p, s) = (&split.prelude, &split.step);
    let hoisted: Vec<TokenStream> = (0..split.hoisted)
        .map(|k| {
            let f = ident(&format!("hoisted_{k}"));
            quote!(arena.step_inputs.#f = arena.hoisted.#f;)
        })
        .collect();
    let tokens = find(p, &p.inputs, TOKENS)?;
    let x_t = find(s, &s.inputs, STATE)?;
    let t = find(s, &s.inputs, TIME)?;
    let velocity = find(s, &s.outputs, VELOCITY)?;
    let numel = |g: &Graph, v: ValueId| g.ty(v).map_or(0, |t| t.numel());
    let x_id = s
        .inputs
        .iter()
        .copied()
        .find(|&i| s.values[i].name == STATE);
    let t_id = s.inputs.iter().copied().find(|&i| s.values[i].name == TIME);
    let tok_id = p.inputs.first().copied();
    let (nx, nt, ntok) = (
        lit(x_id.map_or(0, |v| numel(s, v))),
        lit(t_id.map_or(0, |v| numel(s, v))),
        lit(tok_id.map_or(0, |v| numel(p, v))),
    );
    let steps_l = lit(steps);
    let steps_u64 = proc_macro2::Literal::u64_suffixed(steps as u64);
    let times = grid.times.iter().map(|&t| super::lower::f32_lit(t));
    let dts = grid.dts.iter().map(|&d| super::lower::f32_lit(d));
    let shape_of = |g: &Graph, list: &[ValueId], name: &str| {
        list.iter()
            .copied()
            .find(|&i| g.values[i].name == name)
            .map(|v| ident(&format!("{}_SHAPE", names::upper(&g.values[v].name))))
    };
    let shapes: Vec<TokenStream> = [
        shape_of(s, &s.inputs, STATE),
        shape_of(s, &s.inputs, TIME),
        shape_of(s, &s.outputs, VELOCITY),
    ]
    .into_iter()
    .flatten()
    .map(|c| quote!(pub use step::#c;))
    .collect();
    let tok_shape = shape_of(p, &p.inputs, TOKENS).map(|c| quote!(pub use prelude::#c;));

    // The integer share of `FLOPS` and `SAMPLE_FLOPS` (as in the parts; 0 for f32 modules).
    let (pre_i8, step_i8) = (passes::int8_ops(p), passes::int8_ops(s));
    let int8_ops = {
        let run_i8 = proc_macro2::Literal::u64_unsuffixed(pre_i8 + step_i8);
        let sample_i8 = proc_macro2::Literal::u64_unsuffixed(pre_i8 + steps as u64 * step_i8);
        quote! {
            /// The part of `FLOPS` done in int8 GEMMs (integer multiply-adds, counted 2 each).
            pub const INT8_OPS: u64 = #run_i8;

            /// The part of `SAMPLE_FLOPS` done in int8 GEMMs.
            pub const SAMPLE_INT8_OPS: u64 = #sample_i8;
        }
    };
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

        /// Bytes of the static arena `run` and `sample` work in (both parts' arenas and the
        /// hoisted values).
        pub const ARENA_BYTES: usize = core::mem::size_of::<Arena>();

        /// Bytes of the packed weights (in read-only memory), both parts.
        pub const WEIGHT_BYTES: usize = prelude::WEIGHT_BYTES + step::WEIGHT_BYTES;

        /// Floating-point operations per `run` (prelude and one step).
        pub const FLOPS: u64 = prelude::FLOPS + step::FLOPS;

        /// Floating-point operations per `sample`: the prelude once, the step per Euler step.
        pub const SAMPLE_FLOPS: u64 = prelude::FLOPS + #steps_u64 * step::FLOPS;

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
            arena.step_inputs.#x_t = inputs.#x_t;
            arena.step_inputs.#t = inputs.#t;
            step::run(&mut arena.step, &arena.step_inputs, outputs);
        }

        /// Integrates every candidate from `bases` (`x` at `t = 0`) to `t = 1` in
        /// [`EULER_STEPS`] Euler steps, `x += EULER_DT[i] · velocity(x, EULER_TIMES[i])`, and
        /// writes the result to `out`. The token-only part runs once.
        pub fn sample(arena: &mut Arena, tokens: &[f32; #ntok], bases: &[f32; #nx], out: &mut [f32; #nx]) {
            run_prelude(arena, tokens);
            arena.step_inputs.#x_t = *bases;
            for (&t, &dt) in EULER_TIMES.iter().zip(EULER_DT.iter()) {
                arena.step_inputs.#t = [t; #nt];
                step::run(&mut arena.step, &arena.step_inputs, &mut arena.step_outputs);
                for (x, v) in arena.step_inputs.#x_t.iter_mut().zip(arena.step_outputs.#velocity.iter()) {
                    *x += dt * *v;
                }
            }
            *out = arena.step_inputs.#x_t;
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
    let source = format!(
        "// @generated by blind-compiler {} from {file_name} (opset {}). Do not edit.\n\
         // Module `{module}`: a rectified-flow head. `run` evaluates the velocity once; `sample`\n\
         // runs {steps} Euler steps, the token-only part (`prelude`) once and the rest (`step`) per step.\n\n\
         {body}\n\
         /// The part of the graph that depends only on the tokens.\n\
         pub mod prelude {{\n{}\n}}\n\n\
         /// The part of the graph run per Euler step.\n\
         pub mod step {{\n{}\n}}\n",
        env!("CARGO_PKG_VERSION"),
        g.opset,
        pre.source,
        step.source,
    );
    let (a, b) = (&pre.report, &step.report);
    let report = Report {
        arena_bytes: a.arena_bytes + b.arena_bytes,
        arena_lower_bound_bytes: a.arena_lower_bound_bytes + b.arena_lower_bound_bytes,
        arena_naive_bytes: a.arena_naive_bytes + b.arena_naive_bytes,
        weight_bytes: a.weight_bytes + b.weight_bytes,
        weight_payload_bytes: a.weight_payload_bytes + b.weight_payload_bytes,
        parameter_bytes: a.parameter_bytes + b.parameter_bytes,
        flops: a.flops + b.flops,
        kernel_calls: a.kernel_calls + b.kernel_calls,
        lines: source.lines().count(),
        sampler: Some(grid.to_string()),
    };
    Ok(Generated {
        source,
        weights: pre.weights,
        extra_files: vec![(Generated::weights_file(&step_module), step.weights)],
        report,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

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
