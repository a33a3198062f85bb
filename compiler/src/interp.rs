//! The reference interpreter: evaluates a simplified [`Graph`] node by node with each op's
//! reference evaluation. It is the oracle for codegen, fusion and int8 calibration.

use std::sync::Arc;

use crate::error::{Error, NodeProblem, Result};
use crate::ir::{Graph, Tensor, ValueId};
use crate::ops::{EvalCtx, Operator};

/// Runs a graph that went through [`crate::passes::simplify`].
pub struct Interpreter<'g> {
    g: &'g Graph,
    ctx: EvalCtx,
}

impl<'g> Interpreter<'g> {
    /// Fails when some value has no static type (the passes have not run).
    pub fn new(g: &'g Graph) -> Result<Interpreter<'g>> {
        for n in &g.nodes {
            for &v in n.inputs.iter().chain(&n.outputs).flatten() {
                if g.values[v].ty.is_none() {
                    return Err(Error::Model {
                        model: g.source.clone(),
                        msg: format!(
                            "value '{}' has no static type: run passes::simplify first",
                            g.values[v].name
                        ),
                    });
                }
            }
        }
        Ok(Interpreter {
            g,
            ctx: EvalCtx::default(),
        })
    }

    /// Accumulate sums in f64 instead of f32.
    pub fn accumulate_f64(mut self, on: bool) -> Self {
        self.ctx.accumulate_f64 = on;
        self
    }

    /// Evaluates the graph on `inputs` (in graph-input order) and returns the graph outputs.
    pub fn run(&self, inputs: &[Tensor]) -> Result<Vec<Tensor>> {
        self.run_traced(inputs, |_, _| {})
    }

    /// Like [`run`](Self::run), and calls `trace` with every value computed by a node.
    pub fn run_traced(
        &self,
        inputs: &[Tensor],
        mut trace: impl FnMut(ValueId, &Tensor),
    ) -> Result<Vec<Tensor>> {
        let g = self.g;
        let model_err = |msg: String| Error::Model {
            model: g.source.clone(),
            msg,
        };
        if inputs.len() != g.inputs.len() {
            return Err(model_err(format!(
                "the graph has {} inputs, {} were given",
                g.inputs.len(),
                inputs.len()
            )));
        }
        let mut env: Vec<Option<Arc<Tensor>>> = g.values.iter().map(|v| v.konst.clone()).collect();
        for (&id, t) in g.inputs.iter().zip(inputs) {
            let v = &g.values[id];
            let want = v.ty.as_ref();
            if want != Some(&t.ty()) {
                return Err(model_err(format!(
                    "input '{}' must be {}, got {}",
                    v.name,
                    want.map_or("?".to_string(), |w| w.to_string()),
                    t.ty()
                )));
            }
            env[id] = Some(Arc::new(t.clone()));
        }
        for n in &g.nodes {
            let node_err = |msg: String| Error::Node {
                model: g.source.clone(),
                problem: NodeProblem {
                    node: n.name.clone(),
                    op: n.op_type().to_string(),
                    msg,
                },
            };
            let args: Vec<Option<&Tensor>> = n
                .inputs
                .iter()
                .map(|i| i.and_then(|i| env[i].as_deref()))
                .collect();
            if let Some(pos) = n
                .inputs
                .iter()
                .zip(&args)
                .position(|(i, a)| i.is_some() && a.is_none())
            {
                return Err(node_err(format!("input {pos} was not computed before use")));
            }
            let outs = n.op.eval(&args, &self.ctx).map_err(|e| node_err(e.0))?;
            if outs.len() < n.outputs.len() {
                return Err(node_err(format!(
                    "declares {} outputs but produced {}",
                    n.outputs.len(),
                    outs.len()
                )));
            }
            for (o, t) in n.outputs.iter().zip(outs) {
                if let Some(o) = *o {
                    if g.values[o].ty.as_ref() != Some(&t.ty()) {
                        return Err(node_err(format!(
                            "output '{}' evaluated to {} but shape inference gave {}",
                            g.values[o].name,
                            t.ty(),
                            g.values[o]
                                .ty
                                .as_ref()
                                .map_or("?".to_string(), |t| t.to_string())
                        )));
                    }
                    trace(o, &t);
                    env[o] = Some(Arc::new(t));
                }
            }
        }
        g.outputs
            .iter()
            .map(|&o| {
                env[o].as_deref().cloned().ok_or_else(|| {
                    model_err(format!("output '{}' was never computed", g.values[o].name))
                })
            })
            .collect()
    }
}
