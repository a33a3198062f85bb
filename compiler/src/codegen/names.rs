//! Rust identifiers for ONNX names: snake case, keywords avoided, collisions numbered.

use proc_macro2::Ident;

use crate::ir::{Graph, ValueId};

const KEYWORDS: &[&str] = &[
    "as", "async", "await", "box", "break", "const", "continue", "crate", "dyn", "else", "enum",
    "extern", "false", "fn", "for", "gen", "if", "impl", "in", "let", "loop", "match", "mod",
    "move", "mut", "priv", "pub", "ref", "return", "self", "static", "struct", "super", "trait",
    "true", "try", "type", "unsafe", "use", "where", "while", "yield", "abstract", "become", "do",
    "final", "macro", "override", "typeof", "unsized", "virtual",
];

/// `name` as a snake-case identifier.
pub fn snake(name: &str) -> String {
    let mut s = String::new();
    let mut prev_lower = false;
    for c in name.chars() {
        if c.is_ascii_alphanumeric() {
            if c.is_ascii_uppercase() && prev_lower {
                s.push('_');
            }
            prev_lower = c.is_ascii_lowercase() || c.is_ascii_digit();
            s.push(c.to_ascii_lowercase());
        } else {
            if !s.ends_with('_') {
                s.push('_');
            }
            prev_lower = false;
        }
    }
    let s = s.trim_matches('_').to_string();
    let s = if s.is_empty() { "t".to_string() } else { s };
    let s = if s.starts_with(|c: char| c.is_ascii_digit()) {
        format!("t_{s}")
    } else {
        s
    };
    if KEYWORDS.contains(&s.as_str()) {
        format!("{s}_")
    } else {
        s
    }
}

/// `name` as an upper-case constant name.
pub fn upper(name: &str) -> String {
    snake(name).trim_end_matches('_').to_ascii_uppercase()
}

/// Field names for a list of values (graph inputs or outputs), unique within the list.
pub fn fields(g: &Graph, list: &[ValueId]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for &v in list {
        let base = snake(&g.values[v].name);
        let mut name = base.clone();
        let mut k = 2;
        while out.contains(&name) {
            name = format!("{base}_{k}");
            k += 1;
        }
        out.push(name);
    }
    out
}

/// The field identifier of value `v` in `list`.
pub fn field(g: &Graph, v: ValueId, list: &[ValueId]) -> Ident {
    let names = fields(g, list);
    let i = list.iter().position(|&x| x == v).unwrap_or(0);
    super::lower::ident(names.get(i).map_or("t", String::as_str))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn snake_case_names() {
        assert_eq!(snake("speed"), "speed");
        assert_eq!(snake("modeProb"), "mode_prob");
        assert_eq!(snake("onnx::Add_12"), "onnx_add_12");
        assert_eq!(snake("3d"), "t_3d");
        assert_eq!(snake("type"), "type_");
        assert_eq!(snake("::"), "t");
        assert_eq!(upper("blind.speed_bin_centers"), "BLIND_SPEED_BIN_CENTERS");
    }
}
