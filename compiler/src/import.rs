//! `ModelProto` → [`Graph`]: names resolved to value ids, attributes parsed into typed ops,
//! dynamic input dimensions pinned. Every node problem is collected and reported at once.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::Arc;

use crate::error::{Error, NodeProblem, Result};
use crate::ir::{DType, Graph, Node, ShapeDisplay, TensorType, ValueId};
use crate::onnx::{self, ModelProto, Source, proto};
use crate::ops::{Attr, Attrs, Op, ParseCtx};

/// The oldest and newest opset of the default domain the importer accepts.
pub const MIN_OPSET: i64 = 7;
pub const MAX_OPSET: i64 = 28;
/// The newest ONNX IR version the importer accepts.
pub const MAX_IR_VERSION: i64 = 14;

/// Import options.
#[derive(Clone, Debug, Default)]
pub struct ImportOptions {
    /// Shapes for graph inputs, by name; required for inputs with dynamic dimensions.
    pub input_shapes: Vec<(String, Vec<usize>)>,
}

impl ImportOptions {
    /// Parses `name=1,12` as given to `--input-shape`.
    pub fn parse_input_shape(spec: &str) -> std::result::Result<(String, Vec<usize>), String> {
        let (name, dims) = spec
            .split_once('=')
            .ok_or_else(|| format!("'{spec}': expected NAME=D1,D2,... (e.g. speed=1,12)"))?;
        if name.is_empty() {
            return Err(format!("'{spec}': the input name is empty"));
        }
        let dims = if dims.trim().is_empty() {
            Vec::new()
        } else {
            dims.split(',')
                .map(|d| {
                    d.trim()
                        .parse::<usize>()
                        .map_err(|_| format!("'{spec}': '{d}' is not a dimension"))
                })
                .collect::<std::result::Result<Vec<_>, _>>()?
        };
        Ok((name.to_string(), dims))
    }
}

/// Loads, decodes and imports a model file.
pub fn load(path: &Path, opts: &ImportOptions) -> Result<Graph> {
    let (model, source) = onnx::load_model(path)?;
    import(&model, &source, opts)
}

/// Imports a decoded model.
pub fn import(model: &ModelProto, source: &Source, opts: &ImportOptions) -> Result<Graph> {
    let label = source.label.clone();
    let model_err = |msg: String| Error::Model {
        model: label.clone(),
        msg,
    };
    let ir_version = model.ir_version.unwrap_or(0);
    if ir_version > MAX_IR_VERSION {
        return Err(model_err(format!(
            "IR version {ir_version} is newer than the newest supported ({MAX_IR_VERSION})"
        )));
    }
    let mut opset = None;
    for o in &model.opset_import {
        let domain = o.domain.as_deref().unwrap_or("");
        if domain.is_empty() || domain == "ai.onnx" {
            opset = o.version;
        }
    }
    let opset = opset.ok_or_else(|| {
        model_err("the model imports no opset of the default ONNX domain".to_string())
    })?;
    if !(MIN_OPSET..=MAX_OPSET).contains(&opset) {
        return Err(model_err(format!(
            "opset {opset} of the default domain is not supported (supported: {MIN_OPSET} to {MAX_OPSET})"
        )));
    }
    let gp = model
        .graph
        .as_ref()
        .ok_or_else(|| model_err("the model has no graph".into()))?;

    let mut g = Graph {
        source: label.clone(),
        name: gp.name.clone().unwrap_or_default(),
        opset,
        ir_version,
        producer: format!(
            "{} {}",
            model.producer_name.as_deref().unwrap_or(""),
            model.producer_version.as_deref().unwrap_or("")
        )
        .trim()
        .to_string(),
        metadata: model
            .metadata_props
            .iter()
            .map(|e| {
                (
                    e.key.clone().unwrap_or_default(),
                    e.value.clone().unwrap_or_default(),
                )
            })
            .collect(),
        ..Graph::default()
    };
    let mut by_name: HashMap<String, ValueId> = HashMap::new();
    // Who defines each name, for duplicate-definition messages.
    let mut defined_by: HashMap<String, String> = HashMap::new();

    if !gp.sparse_initializer.is_empty() {
        return Err(model_err("sparse initializers are not supported".into()));
    }
    for init in &gp.initializer {
        let name = init.name.clone().unwrap_or_default();
        if name.is_empty() {
            return Err(model_err("an initializer has no name".into()));
        }
        if let Some(prev) = defined_by.get(&name) {
            return Err(model_err(format!(
                "tensor '{name}' is defined twice (initializer and {prev})"
            )));
        }
        let t = onnx::tensor_from_proto(init, source).map_err(|msg| Error::Tensor {
            model: label.clone(),
            tensor: name.clone(),
            msg,
        })?;
        let id = g.add_value(name.clone(), Some(t.ty()));
        g.values[id].konst = Some(Arc::new(t));
        by_name.insert(name.clone(), id);
        defined_by.insert(name, "an initializer".into());
    }

    // Graph inputs. Older IR versions list initializers among the inputs: those stay constants.
    let mut pinned: BTreeMap<&str, &Vec<usize>> = BTreeMap::new();
    for (n, s) in &opts.input_shapes {
        pinned.insert(n.as_str(), s);
    }
    for vi in &gp.input {
        let name = vi.name.clone().unwrap_or_default();
        if by_name.contains_key(&name)
            && defined_by.get(&name).map(String::as_str) == Some("an initializer")
        {
            continue;
        }
        if defined_by.contains_key(&name) {
            return Err(model_err(format!("graph input '{name}' is listed twice")));
        }
        let ty = input_type(vi, pinned.remove(name.as_str()))
            .map_err(|msg| model_err(format!("graph input '{name}': {msg}")))?;
        let id = g.add_value(name.clone(), Some(ty));
        g.inputs.push(id);
        by_name.insert(name.clone(), id);
        defined_by.insert(name, "a graph input".into());
    }
    if let Some((name, _)) = pinned.into_iter().next() {
        let names: Vec<&str> = gp.input.iter().filter_map(|v| v.name.as_deref()).collect();
        return Err(model_err(format!(
            "--input-shape names '{name}', which is not a graph input (inputs: {})",
            names.join(", ")
        )));
    }

    // First pass: define every node output so that node order does not matter here (the
    // passes sort topologically and report cycles).
    let mut problems = Vec::new();
    let node_names: Vec<String> = gp
        .node
        .iter()
        .enumerate()
        .map(|(i, n)| match n.name.as_deref() {
            Some(s) if !s.is_empty() => s.to_string(),
            _ => format!("#{i} {}", n.op_type.as_deref().unwrap_or("?")),
        })
        .collect();
    let mut out_ids: Vec<Vec<Option<ValueId>>> = Vec::with_capacity(gp.node.len());
    for (ni, n) in gp.node.iter().enumerate() {
        let mut outs = Vec::new();
        for o in &n.output {
            if o.is_empty() {
                outs.push(None);
                continue;
            }
            if let Some(prev) = defined_by.get(o) {
                return Err(model_err(format!(
                    "tensor '{o}' is produced by node '{}' and also by {prev}",
                    node_names[ni]
                )));
            }
            let id = g.add_value(o.clone(), None);
            by_name.insert(o.clone(), id);
            defined_by.insert(o.clone(), format!("node '{}'", node_names[ni]));
            outs.push(Some(id));
        }
        out_ids.push(outs);
    }

    for (ni, n) in gp.node.iter().enumerate() {
        let op_type = n.op_type.clone().unwrap_or_default();
        let domain = n.domain.clone().unwrap_or_default();
        let node_name = node_names[ni].clone();
        let shown_op = if domain.is_empty() || domain == "ai.onnx" {
            op_type.clone()
        } else {
            format!("{domain}::{op_type}")
        };
        let mut problem = |msg: String| {
            problems.push(NodeProblem {
                node: node_name.clone(),
                op: shown_op.clone(),
                msg,
            })
        };
        let mut inputs = Vec::new();
        let mut bad_input = false;
        for i in &n.input {
            if i.is_empty() {
                inputs.push(None);
            } else if let Some(&id) = by_name.get(i) {
                inputs.push(Some(id));
            } else {
                problem(format!(
                    "input '{i}' is not produced by any node, graph input or initializer"
                ));
                bad_input = true;
            }
        }
        if !(domain.is_empty() || domain == "ai.onnx") {
            problem(format!(
                "op '{op_type}' of domain '{domain}' is not supported (only the default ONNX domain is)"
            ));
            continue;
        }
        let attrs = match convert_attrs(n, source) {
            Ok(a) => a,
            Err(msg) => {
                problem(msg);
                continue;
            }
        };
        let ctx = ParseCtx {
            attrs: &attrs,
            opset,
            n_inputs: n.input.len(),
            n_outputs: n.output.len(),
        };
        let op = match Op::parse(&op_type, &ctx) {
            None => {
                problem(format!("op '{op_type}' is not supported"));
                continue;
            }
            Some(Err(e)) => {
                problem(e.0);
                continue;
            }
            Some(Ok(op)) => op,
        };
        let unread = attrs.unread();
        if !unread.is_empty() {
            problem(format!("unsupported attribute(s): {}", unread.join(", ")));
            continue;
        }
        if bad_input {
            continue;
        }
        g.nodes.push(Node {
            name: node_name.clone(),
            op,
            inputs,
            outputs: out_ids[ni].clone(),
        });
    }
    if !problems.is_empty() {
        return Err(Error::Nodes {
            model: label,
            problems,
        });
    }

    let mut seen = Vec::new();
    for vi in &gp.output {
        let name = vi.name.clone().unwrap_or_default();
        let id = *by_name.get(&name).ok_or_else(|| {
            model_err(format!(
                "graph output '{name}' is not produced by any node, input or initializer"
            ))
        })?;
        if seen.contains(&id) {
            return Err(model_err(format!("graph output '{name}' is listed twice")));
        }
        seen.push(id);
        g.outputs.push(id);
    }
    if g.outputs.is_empty() {
        return Err(model_err("the graph has no outputs".into()));
    }
    Ok(g)
}

/// The static type of a graph input, with dynamic dimensions taken from `pinned`.
fn input_type(
    vi: &proto::ValueInfoProto,
    pinned: Option<&Vec<usize>>,
) -> std::result::Result<TensorType, String> {
    use proto::tensor_shape_proto::dimension::Value as Dim;
    use proto::type_proto::Value as Ty;
    let tt = match vi.r#type.as_ref().and_then(|t| t.value.as_ref()) {
        Some(Ty::TensorType(t)) => t,
        Some(_) => {
            return Err(
                "only tensor inputs are supported (not sequences, maps or optionals)".into(),
            );
        }
        None => return Err("no type".into()),
    };
    let code = tt.elem_type.unwrap_or(0);
    let dtype = DType::from_onnx_code(code)
        .map_err(|n| format!("element type {n} ({code}) is not supported"))?;
    let dims: Vec<Option<i64>> = match &tt.shape {
        None => {
            return match pinned {
                Some(p) => Ok(TensorType::new(dtype, p.clone())?),
                None => {
                    Err("the shape is unknown; give it with --input-shape NAME=D1,D2,...".into())
                }
            };
        }
        Some(s) => s
            .dim
            .iter()
            .map(|d| match &d.value {
                Some(Dim::DimValue(v)) => Some(*v),
                _ => None,
            })
            .collect(),
    };
    let dim_label = |i: usize| -> String {
        let s = tt.shape.as_ref().map(|s| &s.dim[i]);
        match s.and_then(|d| d.value.as_ref()) {
            Some(Dim::DimParam(p)) => format!("dimension {i} ('{p}')"),
            _ => format!("dimension {i}"),
        }
    };
    if let Some(p) = pinned {
        if p.len() != dims.len() {
            return Err(format!(
                "--input-shape gives rank {} but the input has rank {}",
                p.len(),
                dims.len()
            ));
        }
        for (i, (&want, have)) in p.iter().zip(&dims).enumerate() {
            if let Some(h) = have
                && *h != want as i64
            {
                return Err(format!(
                    "--input-shape gives {} for {} but the model fixes it to {h}",
                    want,
                    dim_label(i)
                ));
            }
        }
        return TensorType::new(dtype, p.clone());
    }
    let mut shape = Vec::with_capacity(dims.len());
    for (i, d) in dims.iter().enumerate() {
        match d {
            Some(v) if *v >= 0 => shape.push(*v as usize),
            Some(v) => return Err(format!("{} is negative ({v})", dim_label(i))),
            None => {
                let known: Vec<String> = dims
                    .iter()
                    .map(|d| d.map_or("?".to_string(), |v| v.to_string()))
                    .collect();
                return Err(format!(
                    "{} is dynamic; pin it with --input-shape {}={}",
                    dim_label(i),
                    vi.name.as_deref().unwrap_or(""),
                    known.join(",")
                ));
            }
        }
    }
    TensorType::new(dtype, shape).map_err(|e| format!("{e} (shape {})", ShapeDisplay(&[])))
}

fn convert_attrs(n: &proto::NodeProto, source: &Source) -> std::result::Result<Attrs, String> {
    use proto::attribute_proto::AttributeType as T;
    let mut map = BTreeMap::new();
    for a in &n.attribute {
        let name = a.name.clone().unwrap_or_default();
        if a.ref_attr_name.is_some() {
            return Err(format!(
                "attribute '{name}' refers to a function attribute; functions are not supported"
            ));
        }
        let ty = a.r#type.and_then(|t| T::try_from(t).ok());
        let s = |b: &Vec<u8>| String::from_utf8_lossy(b).into_owned();
        let v = match ty {
            Some(T::Float) => Attr::Float(a.f.unwrap_or(0.0)),
            Some(T::Int) => Attr::Int(a.i.unwrap_or(0)),
            Some(T::String) => Attr::String(a.s.as_ref().map(s).unwrap_or_default()),
            Some(T::Tensor) => {
                let t = a
                    .t
                    .as_ref()
                    .ok_or_else(|| format!("attribute '{name}' of type TENSOR has no tensor"))?;
                Attr::Tensor(
                    onnx::tensor_from_proto(t, source)
                        .map_err(|e| format!("attribute '{name}': {e}"))?,
                )
            }
            Some(T::Floats) => Attr::Floats(a.floats.clone()),
            Some(T::Ints) => Attr::Ints(a.ints.clone()),
            Some(T::Strings) => Attr::Strings(a.strings.iter().map(s).collect()),
            Some(other) => {
                return Err(format!(
                    "attribute '{name}' has type {}, which is not supported",
                    other.as_str_name()
                ));
            }
            None => {
                // IR < 3 files may omit the type: infer it from the field that is set.
                if let Some(f) = a.f {
                    Attr::Float(f)
                } else if let Some(i) = a.i {
                    Attr::Int(i)
                } else if let Some(b) = &a.s {
                    Attr::String(s(b))
                } else if !a.ints.is_empty() {
                    Attr::Ints(a.ints.clone())
                } else if !a.floats.is_empty() {
                    Attr::Floats(a.floats.clone())
                } else {
                    return Err(format!("attribute '{name}' has no type"));
                }
            }
        };
        if map.insert(name.clone(), v).is_some() {
            return Err(format!("attribute '{name}' is given twice"));
        }
    }
    Ok(Attrs::new(map))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_input_shape_specs() {
        assert_eq!(
            ImportOptions::parse_input_shape("speed=1,12").unwrap(),
            ("speed".to_string(), vec![1, 12])
        );
        assert_eq!(
            ImportOptions::parse_input_shape("t=").unwrap(),
            ("t".to_string(), vec![])
        );
        assert!(ImportOptions::parse_input_shape("speed").is_err());
        assert!(ImportOptions::parse_input_shape("speed=1,x").is_err());
        assert!(ImportOptions::parse_input_shape("=1").is_err());
    }
}
