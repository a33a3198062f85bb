fn main() {
    let path = std::env::args().nth(1).unwrap();
    let mut g =
        blind_compiler::import::load(std::path::Path::new(&path), &Default::default()).unwrap();
    blind_compiler::passes::simplify(&mut g).unwrap();
    match blind_compiler::codegen::generate(&g, &blind_compiler::codegen::Options::new("demo")) {
        Ok(out) => {
            println!("{}", out.source);
            eprintln!("{:?}", out.report);
        }
        Err(e) => eprintln!("{e}"),
    }
}
