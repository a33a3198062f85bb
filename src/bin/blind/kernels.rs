//! Which kernel paths this build runs, against what the CPU could run.
//!
//! `blind-runtime` picks its SIMD paths from the target features the build enables, not at
//! run time (firmware builds for one known core). A plain `cargo build --release` targets
//! baseline x86-64 and runs the portable kernels; `eval` and `aeb eval` then take several
//! times longer than a build for the machine's own CPU. This module says so once, before
//! the work starts.

/// The x86-64 feature levels the runtime has kernels for, from the slowest up.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum Level {
    /// The portable kernels (baseline x86-64 has SSE2 only).
    Portable,
    /// AVX2 and FMA.
    Avx2Fma,
    /// AVX-512F and FMA (the int8 kernels also want AVX-512 VNNI).
    Avx512,
}

impl Level {
    fn name(self) -> &'static str {
        match self {
            Level::Portable => "the portable kernels",
            Level::Avx2Fma => "AVX2+FMA",
            Level::Avx512 => "AVX-512",
        }
    }

    /// What the build enables.
    fn built() -> Level {
        if cfg!(all(target_feature = "avx512f", target_feature = "fma")) {
            Level::Avx512
        } else if cfg!(all(target_feature = "avx2", target_feature = "fma")) {
            Level::Avx2Fma
        } else {
            Level::Portable
        }
    }

    /// What this CPU supports (`Portable` off x86-64).
    fn detected() -> Level {
        #[cfg(target_arch = "x86_64")]
        {
            let fma = std::arch::is_x86_feature_detected!("fma");
            if fma && std::arch::is_x86_feature_detected!("avx512f") {
                return Level::Avx512;
            }
            if fma && std::arch::is_x86_feature_detected!("avx2") {
                return Level::Avx2Fma;
            }
        }
        Level::Portable
    }
}

/// The note for a build at `built` on a CPU at `cpu`, or `None` when the build already uses
/// the best path the CPU has.
fn note_for(built: Level, cpu: Level) -> Option<String> {
    (cpu > built).then(|| {
        format!(
            "note: this build runs {} but this CPU has {}; a build for it evaluates several \
             times faster: RUSTFLAGS=\"-C target-cpu=native\" cargo build --release --bin blind",
            built.name(),
            cpu.name()
        )
    })
}

/// Prints the note (to stderr) when this CPU could run faster kernels than the build does.
pub fn note_slow_build() {
    if let Some(note) = note_for(Level::built(), Level::detected()) {
        eprintln!("{note}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn notes_only_a_cpu_ahead_of_the_build() {
        use Level::*;
        let levels = [Portable, Avx2Fma, Avx512];
        for built in levels {
            for cpu in levels {
                let note = note_for(built, cpu);
                assert_eq!(note.is_some(), cpu > built, "{built:?} on {cpu:?}");
                if let Some(n) = note {
                    assert!(n.contains(built.name()) && n.contains(cpu.name()), "{n}");
                    assert!(n.contains("target-cpu=native"), "{n}");
                }
            }
        }
    }

    #[test]
    fn the_build_never_outruns_the_cpu_it_runs_on() {
        // A binary that uses features the CPU lacks would not get this far.
        assert!(Level::built() <= Level::detected());
    }
}
