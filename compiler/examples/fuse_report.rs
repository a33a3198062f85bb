//! Prints, per model, what the fusion rewrites did and checks the optimized graph against the
//! simplified one on the golden sets (a development aid; the tests assert the same).
fn main() {
    for path in std::env::args().skip(1) {
        let p = std::path::Path::new(&path);
        let mut a = blind_compiler::import::load(p, &Default::default()).unwrap();
        blind_compiler::passes::simplify(&mut a).unwrap();
        let mut b = a.clone();
        let rep = blind_compiler::passes::fuse::fuse(&mut b).unwrap();
        println!(
            "{path}: {} -> {} nodes, {:?}",
            a.nodes.len(),
            b.nodes.len(),
            rep
        );
        println!("  ops: {:?}", b.op_histogram());
        for dir in blind_compiler::testset::default_dirs(p) {
            let set = blind_compiler::testset::load(&dir).unwrap();
            let ins = blind_compiler::testset::inputs_for(&a, &set).unwrap();
            let oa = blind_compiler::interp::Interpreter::new(&a)
                .unwrap()
                .run(&ins)
                .unwrap();
            let ob = blind_compiler::interp::Interpreter::new(&b)
                .unwrap()
                .run(&ins)
                .unwrap();
            for (x, y) in oa.iter().zip(&ob) {
                let c = blind_compiler::testset::compare(x, y, Default::default());
                println!(
                    "  {} max abs {:.2e} ok {}",
                    dir.display(),
                    c.max_abs,
                    c.ok()
                );
            }
        }
    }
}
