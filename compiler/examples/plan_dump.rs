fn main() {
    let path = std::env::args().nth(1).unwrap();
    let mut g =
        blind_compiler::import::load(std::path::Path::new(&path), &Default::default()).unwrap();
    blind_compiler::passes::simplify(&mut g).unwrap();
    let p = blind_compiler::codegen::plan::plan(&g);
    let mut seen = std::collections::BTreeMap::new();
    for (v, s) in p.storage.iter().enumerate() {
        if let blind_compiler::codegen::plan::Storage::Arena(r) = s {
            let prod = g
                .nodes
                .iter()
                .position(|n| n.outputs.contains(&Some(v)))
                .unwrap_or(0);
            let last = g
                .nodes
                .iter()
                .rposition(|n| n.inputs.contains(&Some(v)))
                .unwrap_or(prod);
            let e = seen.entry(r.offset).or_insert(vec![]);
            e.push((
                prod,
                last,
                r.len,
                g.values[v].name.clone(),
                g.nodes[prod].op_type(),
            ));
        }
    }
    for (off, vs) in seen {
        for v in vs {
            println!("{off:>8} {:>4}-{:<4} {:>6} {} {}", v.0, v.1, v.2, v.4, v.3);
        }
    }
}
