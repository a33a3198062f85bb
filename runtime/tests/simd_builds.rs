//! The kernels' SIMD paths are chosen by the target features a build enables, so a default
//! build tests only the portable and SSE2 paths. This test rebuilds the crate's unit tests with
//! the x86-64 features the vector paths use (AVX2 + FMA; AVX-512F + VNNI) and runs them: each
//! path is then checked bit for bit against its portable reference, as in the default build.
//!
//! Each configuration compiles in its own target folder (`target/simd-<name>`, debug, about a
//! minute the first time), for the host triple named explicitly so that the features reach the
//! tests and not the build scripts. A configuration this CPU cannot execute is still compiled,
//! and the test says on stderr that it did not run it.

use std::path::{Path, PathBuf};
use std::process::Command;

struct Config {
    name: &'static str,
    features: &'static str,
    /// Whether this CPU can run the build.
    runs: bool,
}

fn configs() -> Vec<Config> {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        vec![
            Config {
                name: "avx2-fma",
                features: "+avx2,+fma",
                runs: has!("avx2") && has!("fma"),
            },
            Config {
                name: "avx512",
                features: "+avx2,+fma,+avx512f,+avx512bw,+avx512vl,+avx512vnni",
                runs: has!("avx512f")
                    && has!("avx512bw")
                    && has!("avx512vl")
                    && has!("avx512vnni")
                    && has!("fma"),
            },
        ]
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        Vec::new()
    }
}

fn workspace_target() -> PathBuf {
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR"));
    match std::env::var_os("CARGO_TARGET_DIR").map(PathBuf::from) {
        Some(t) if t.is_absolute() => t,
        // Relative: cargo took it from the folder it started in, normally the workspace root;
        // this test runs in the package's folder.
        Some(t) => manifest.join("..").join(t),
        None => manifest.join("..").join("target"),
    }
}

/// The host's target triple (`rustc -vV`). The builds name it with `--target`: without one,
/// cargo applies `RUSTFLAGS` to build scripts too, and a dependency's build script compiled
/// for features this CPU lacks dies of an illegal instruction before any test is compiled.
fn host_triple() -> String {
    let rustc = std::env::var_os("RUSTC").unwrap_or_else(|| "rustc".into());
    let out = Command::new(&rustc)
        .arg("-vV")
        .output()
        .unwrap_or_else(|e| panic!("cannot run {rustc:?} -vV: {e}"));
    let text = String::from_utf8_lossy(&out.stdout);
    text.lines()
        .find_map(|l| l.strip_prefix("host: "))
        .map(str::to_owned)
        .unwrap_or_else(|| panic!("{rustc:?} -vV names no host:\n{text}"))
}

#[test]
fn unit_tests_pass_with_each_simd_path() {
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let host = host_triple();
    for c in configs() {
        let mut cmd = Command::new(&cargo);
        cmd.args(["test", "--quiet", "-p", "blind-runtime", "--lib"])
            .args(["--target", &host])
            .arg("--manifest-path")
            .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("Cargo.toml"))
            .arg("--target-dir")
            .arg(workspace_target().join(format!("simd-{}", c.name)))
            .env_remove("CARGO_TARGET_DIR")
            .env_remove("CARGO_ENCODED_RUSTFLAGS")
            .env("RUSTFLAGS", format!("-C target-feature={}", c.features));
        if !c.runs {
            cmd.arg("--no-run");
        }
        let out = cmd
            .output()
            .unwrap_or_else(|e| panic!("{}: cannot run {cargo:?}: {e}", c.name));
        assert!(
            out.status.success(),
            "the unit tests fail with -C target-feature={}:\n{}{}",
            c.features,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        let stdout = String::from_utf8_lossy(&out.stdout);
        if c.runs {
            assert!(
                stdout.contains("test result: ok"),
                "{}: no test ran:\n{stdout}",
                c.name
            );
        } else {
            eprintln!(
                "{}: compiled, not run (this CPU lacks {})",
                c.name, c.features
            );
        }
    }
}
