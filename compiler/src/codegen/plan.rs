//! The memory plan: where every value lives (graph input or output field, weight blob, or a
//! region of the static arena) and which arena values share bytes.
//!
//! Arena values are grouped when they must share storage (an alias op such as `Reshape`, or an
//! elementwise op computed in place on an input that dies there). Each group lives from its
//! first definition to its last use; groups whose lifetimes do not overlap may share bytes.
//! Offsets are assigned greedily, largest group first, at the lowest offset that does not collide
//! with an already placed group alive at the same time. There is one pool per element type.

use std::collections::BTreeMap;

use super::lower::{Lower, NodeView, Rule};
use crate::ir::{DType, Graph, ValueId};

/// Alignment of every arena and weight region, in bytes.
pub const ALIGN_BYTES: usize = 64;

/// A region of one pool, in elements.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Region {
    pub dtype: DType,
    pub offset: usize,
    pub len: usize,
}

/// Where a value lives at run time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Storage {
    /// A field of `Inputs` (graph input index).
    Input(usize),
    /// A field of `Outputs` (graph output index).
    Output(usize),
    /// A constant: packed into the weight blob when a kernel reads it.
    Const,
    /// A region of the arena.
    Arena(Region),
    /// Never read nor written (dead values).
    Unused,
}

/// Sizes of the plan, in bytes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PlanStats {
    /// The arena as planned (sum of the pools, each padded to the alignment).
    pub arena_bytes: usize,
    /// The most bytes simultaneously live for this schedule: no plan can do better.
    pub lower_bound_bytes: usize,
    /// Every intermediate (and scratch buffer) in its own buffer.
    pub naive_bytes: usize,
}

#[derive(Clone, Debug)]
pub struct Plan {
    pub storage: Vec<Storage>,
    pub rules: Vec<Rule>,
    /// Nodes that need no code: aliases whose output shares the input's storage.
    pub elided: Vec<bool>,
    /// Scratch regions per node.
    pub scratch: Vec<Vec<Region>>,
    /// Elements per pool.
    pub pools: BTreeMap<DType, usize>,
    /// Graph outputs that no node writes (they are graph inputs or constants): copied at the end.
    pub copied_outputs: Vec<usize>,
    pub stats: PlanStats,
}

fn align_elems(dtype: DType) -> usize {
    (ALIGN_BYTES / dtype.size()).max(1)
}

fn round_up(n: usize, to: usize) -> usize {
    n.div_ceil(to) * to
}

struct UnionFind(Vec<usize>);

impl UnionFind {
    fn find(&mut self, mut x: usize) -> usize {
        while self.0[x] != x {
            self.0[x] = self.0[self.0[x]];
            x = self.0[x];
        }
        x
    }
    fn union(&mut self, keep: usize, other: usize) {
        let (a, b) = (self.find(keep), self.find(other));
        if a != b {
            self.0[b] = a;
        }
    }
}

/// Plans storage for a simplified graph; each op's [`Lower`] facet gives its storage rule and
/// scratch needs.
pub fn plan(g: &Graph) -> Plan {
    let lowering = |t: usize| -> &dyn Lower { g.nodes[t].op.lowering() };
    let nv = g.values.len();
    let consumers = g.consumers();
    let producers = g.producers();
    let mut storage = vec![Storage::Unused; nv];
    for (i, &v) in g.inputs.iter().enumerate() {
        storage[v] = Storage::Input(i);
    }
    for (v, val) in g.values.iter().enumerate() {
        if val.konst.is_some() && !g.inputs.contains(&v) {
            storage[v] = Storage::Const;
        }
    }
    let mut copied_outputs = Vec::new();
    for (j, &v) in g.outputs.iter().enumerate() {
        if producers[v].is_some() {
            storage[v] = Storage::Output(j);
        } else {
            copied_outputs.push(j);
        }
    }
    // Last use per value: the latest consumer, or its producer when nothing reads it.
    let last_use: Vec<usize> = (0..nv)
        .map(|v| {
            consumers[v]
                .iter()
                .copied()
                .max()
                .or(producers[v])
                .unwrap_or(0)
        })
        .collect();

    // `alias_of[v]`: the value whose storage v shares (outside the arena, or across groups).
    let mut alias_of: Vec<Option<ValueId>> = vec![None; nv];
    let mut uf = UnionFind((0..nv).collect());
    let mut group_last = last_use.clone();
    let mut rules = Vec::with_capacity(g.nodes.len());
    let mut elided = vec![false; g.nodes.len()];
    let mut in_arena = vec![false; nv];

    for (t, n) in g.nodes.iter().enumerate() {
        let view = NodeView::new(g, n);
        let lower = lowering(t);
        let mut rule = lower.rule(&view);
        // Outputs not already placed in Outputs go to the arena.
        for &o in n.outputs.iter().flatten() {
            if storage[o] == Storage::Unused {
                in_arena[o] = true;
            }
        }
        let out0 = n.outputs.first().copied().flatten();
        match rule {
            Rule::Alias => {
                let (Some(x), Some(y)) = (n.inputs.first().copied().flatten(), out0) else {
                    rules.push(Rule::Kernel);
                    continue;
                };
                if matches!(storage[y], Storage::Output(_)) || storage[x] == Storage::Const {
                    // The output is a graph output: the alias becomes a copy.
                    rule = Rule::Kernel;
                } else if in_arena[x] {
                    let r = uf.find(x);
                    uf.union(r, y);
                    group_last[r] = group_last[r].max(last_use[y]);
                    in_arena[y] = true;
                    elided[t] = true;
                } else {
                    in_arena[y] = false;
                    alias_of[y] = Some(x);
                    storage[y] = storage[x];
                    elided[t] = true;
                }
            }
            Rule::InPlace(i) => {
                let x = n.inputs.get(i).copied().flatten();
                let ok = match (x, out0) {
                    (Some(x), Some(y)) if in_arena[x] && in_arena[y] => {
                        let r = uf.find(x);
                        let others_use_group = n
                            .inputs
                            .iter()
                            .enumerate()
                            .filter(|(k, _)| *k != i)
                            .filter_map(|(_, v)| *v)
                            .any(|v| in_arena[v] && uf.find(v) == r);
                        let same = g.ty(x).map(|t| (t.dtype, t.numel()))
                            == g.ty(y).map(|t| (t.dtype, t.numel()));
                        if group_last[r] == t && !others_use_group && same {
                            uf.union(r, y);
                            group_last[r] = group_last[r].max(last_use[y]);
                            true
                        } else {
                            false
                        }
                    }
                    _ => false,
                };
                if !ok {
                    rule = Rule::Kernel;
                }
            }
            Rule::Kernel => {}
        }
        rules.push(rule);
    }

    // Groups: (root) → (dtype, elements, first def, last use).
    struct Group {
        dtype: DType,
        len: usize,
        start: usize,
        end: usize,
        members: Vec<ValueId>,
    }
    let mut groups: BTreeMap<usize, Group> = BTreeMap::new();
    for v in 0..nv {
        if !in_arena[v] {
            continue;
        }
        let Some(ty) = g.ty(v) else { continue };
        let r = uf.find(v);
        let def = producers[v].unwrap_or(0);
        let e = groups.entry(r).or_insert(Group {
            dtype: ty.dtype,
            len: 0,
            start: def,
            end: def,
            members: Vec::new(),
        });
        e.len = e.len.max(ty.numel());
        e.start = e.start.min(def);
        e.end = e.end.max(last_use[v]);
        e.members.push(v);
    }
    let mut items: Vec<(usize, Group)> = groups.into_iter().collect();
    // Scratch buffers: one group each, alive at their node only.
    let mut scratch_index = Vec::new();
    for (t, n) in g.nodes.iter().enumerate() {
        let view = NodeView::new(g, n);
        for (k, (dtype, len)) in lowering(t).scratch(&view).into_iter().enumerate() {
            scratch_index.push((items.len(), t, k));
            items.push((
                usize::MAX,
                Group {
                    dtype,
                    len,
                    start: t,
                    end: t,
                    members: Vec::new(),
                },
            ));
        }
    }

    let naive_bytes: usize = (0..nv)
        .filter(|&v| in_arena[v])
        .filter_map(|v| g.ty(v))
        .map(|t| t.bytes())
        .sum::<usize>()
        + scratch_index
            .iter()
            .map(|&(i, _, _)| items[i].1.len * items[i].1.dtype.size())
            .sum::<usize>();
    let lower_bound_bytes = (0..g.nodes.len().max(1))
        .map(|t| {
            items
                .iter()
                .filter(|(_, gr)| gr.start <= t && t <= gr.end)
                .map(|(_, gr)| gr.len * gr.dtype.size())
                .sum::<usize>()
        })
        .max()
        .unwrap_or(0);

    // Greedy placement under a few orderings (largest first, longest-lived first, ...), each
    // with first-fit and best-fit gaps; the smallest arena wins. Ties keep the earlier
    // strategy, so the result is deterministic.
    let spans: Vec<Span> = items
        .iter()
        .map(|(_, gr)| Span {
            dtype: gr.dtype,
            size: round_up(gr.len.max(1), align_elems(gr.dtype)),
            start: gr.start,
            end: gr.end,
        })
        .collect();
    let mut best: Option<(usize, Vec<usize>, bool)> = None;
    for key in [Order::Size, Order::Life, Order::Area, Order::Start] {
        for best_fit in [false, true] {
            let order = ordered(&spans, key);
            let bytes = arena_bytes(&place(&spans, &order, best_fit).1);
            if best.as_ref().is_none_or(|b| bytes < b.0) {
                best = Some((bytes, order, best_fit));
            }
        }
    }
    // Then a deterministic local search: swap two groups in the order, keep what does not grow
    // the arena.
    let (mut bytes, mut order, best_fit) = best.unwrap_or_default();
    let mut rng = 0x9E37_79B9_7F4A_7C15u64;
    let n = order.len();
    for _ in 0..if n > 1 { SEARCH_STEPS } else { 0 } {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        let (a, b) = ((rng % n as u64) as usize, ((rng >> 32) % n as u64) as usize);
        order.swap(a, b);
        let candidate = arena_bytes(&place(&spans, &order, best_fit).1);
        if candidate <= bytes {
            bytes = candidate;
        } else {
            order.swap(a, b);
        }
    }
    let (offsets, pools) = place(&spans, &order, best_fit);

    for (i, (_, gr)) in items.iter().enumerate() {
        for &m in &gr.members {
            let len = g.ty(m).map_or(0, |t| t.numel());
            storage[m] = Storage::Arena(Region {
                dtype: gr.dtype,
                offset: offsets[i],
                len,
            });
        }
    }
    // Values aliasing inputs/outputs resolve to their root's storage.
    for v in 0..nv {
        let mut r = v;
        while let Some(a) = alias_of[r] {
            r = a;
        }
        if r != v {
            storage[v] = storage[r];
        }
    }
    let mut scratch = vec![Vec::new(); g.nodes.len()];
    for (i, t, _) in scratch_index {
        let gr = &items[i].1;
        scratch[t].push(Region {
            dtype: gr.dtype,
            offset: offsets[i],
            len: gr.len,
        });
    }
    let arena_bytes = pools.iter().map(|(d, n)| n * d.size()).sum();
    Plan {
        storage,
        rules,
        elided,
        scratch,
        pools,
        copied_outputs,
        stats: PlanStats {
            arena_bytes,
            lower_bound_bytes,
            naive_bytes,
        },
    }
}

/// A group to place: pool, padded size in elements, first and last node.
struct Span {
    dtype: DType,
    size: usize,
    start: usize,
    end: usize,
}

#[derive(Clone, Copy)]
enum Order {
    Size,
    Life,
    Area,
    Start,
}

/// Steps of the local search over placement orders.
const SEARCH_STEPS: usize = 2000;

fn arena_bytes(pools: &BTreeMap<DType, usize>) -> usize {
    pools.iter().map(|(d, n)| n * d.size()).sum()
}

/// The spans' indices sorted by `key`.
fn ordered(spans: &[Span], key: Order) -> Vec<usize> {
    let bytes = |s: &Span| s.size * s.dtype.size();
    let life = |s: &Span| s.end - s.start + 1;
    let mut order: Vec<usize> = (0..spans.len()).collect();
    order.sort_by_key(|&i| {
        let s = &spans[i];
        let k = match key {
            Order::Size => (std::cmp::Reverse(bytes(s)), s.start),
            Order::Life => (std::cmp::Reverse(life(s)), std::cmp::Reverse(bytes(s)).0),
            Order::Area => (std::cmp::Reverse(bytes(s) * life(s)), s.start),
            Order::Start => (std::cmp::Reverse(0), s.start),
        };
        (k, i)
    });
    order
}

/// Places the spans in `order`, each at an offset of its pool where no span alive at the same
/// time overlaps it: the lowest such offset, or with `best_fit` the tightest gap.
fn place(spans: &[Span], order: &[usize], best_fit: bool) -> (Vec<usize>, BTreeMap<DType, usize>) {
    let mut offsets = vec![0usize; spans.len()];
    let mut placed: Vec<usize> = Vec::new();
    let mut pools: BTreeMap<DType, usize> = BTreeMap::new();
    for &i in order {
        let s = &spans[i];
        let mut busy: Vec<(usize, usize)> = placed
            .iter()
            .map(|&p| (p, &spans[p]))
            .filter(|(_, o)| o.dtype == s.dtype && o.start <= s.end && s.start <= o.end)
            .map(|(p, o)| (offsets[p], o.size))
            .collect();
        busy.sort();
        // Gaps between busy regions (the last one unbounded).
        let mut gaps: Vec<(usize, usize)> = Vec::new();
        let mut at = 0;
        for (bo, bl) in busy {
            if bo > at {
                gaps.push((at, bo - at));
            }
            at = at.max(bo + bl);
        }
        gaps.push((at, usize::MAX));
        let fits = gaps.iter().filter(|g| g.1 >= s.size);
        let off = if best_fit {
            fits.min_by_key(|g| (g.1, g.0)).map_or(at, |g| g.0)
        } else {
            fits.map(|g| g.0).next().unwrap_or(at)
        };
        offsets[i] = off;
        placed.push(i);
        let p = pools.entry(s.dtype).or_insert(0);
        *p = (*p).max(off + s.size);
    }
    (offsets, pools)
}
