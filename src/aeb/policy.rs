//! Trigger policies: from "which candidates collide" to "brake or not".

use std::fmt;

/// How a candidate set's collision results become one trigger decision.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Policy {
    /// Trigger when every candidate collides (the paper's rule). An empty set never triggers.
    All,
    /// Trigger when at least one candidate collides.
    Any,
    /// Trigger when the colliding candidates hold at least this share of the set's weight.
    /// Weights are normalised by their sum over the queried set (uniform when that sum is not
    /// positive and finite), so θ means the same for every method; θ → 0⁺ approaches `Any`
    /// and θ = 1 approaches `All`.
    Weighted(f32),
}

impl Policy {
    /// `all`, `any`, then weighted thresholds θ = 0.1, 0.2, …, 0.9: the operating curve.
    pub fn sweep() -> Vec<Policy> {
        let mut v = vec![Policy::All, Policy::Any];
        v.extend((1..10).map(|i| Policy::Weighted(i as f32 / 10.0)));
        v
    }

    /// Whether the policy fires given per-candidate collision flags and weights (same length;
    /// extra entries of the longer slice are ignored).
    pub fn fires(&self, collides: &[bool], weights: &[f32]) -> bool {
        match *self {
            Policy::All => !collides.is_empty() && collides.iter().all(|&c| c),
            Policy::Any => collides.iter().any(|&c| c),
            Policy::Weighted(theta) => {
                let n = collides.len().min(weights.len());
                if n == 0 {
                    return false;
                }
                let (c, w) = (&collides[..n], &weights[..n]);
                let clean = |x: f32| if x.is_finite() && x > 0.0 { x } else { 0.0 };
                let total: f32 = w.iter().map(|&x| clean(x)).sum();
                let hit: f32 = if total > 0.0 && total.is_finite() {
                    c.iter()
                        .zip(w)
                        .filter(|(c, _)| **c)
                        .map(|(_, &x)| clean(x) / total)
                        .sum()
                } else {
                    c.iter().filter(|&&c| c).count() as f32 / n as f32
                };
                // A hair of slack so that θ = 1 with every candidate colliding still fires
                // despite rounding in the normalised sum.
                hit >= theta - 1e-6
            }
        }
    }

    /// Parses `all`, `any` or `w0.3` (weighted, θ = 0.3).
    pub fn parse(s: &str) -> Option<Policy> {
        match s {
            "all" => Some(Policy::All),
            "any" => Some(Policy::Any),
            _ => {
                let theta: f32 = s.strip_prefix('w')?.parse().ok()?;
                (theta.is_finite() && theta > 0.0 && theta <= 1.0)
                    .then_some(Policy::Weighted(theta))
            }
        }
    }
}

impl fmt::Display for Policy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Policy::All => write!(f, "all"),
            Policy::Any => write!(f, "any"),
            Policy::Weighted(t) => write!(f, "w{t}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn all_any_weighted() {
        let c = [true, false, true];
        let w = [0.5, 0.3, 0.2];
        assert!(!Policy::All.fires(&c, &w));
        assert!(Policy::Any.fires(&c, &w));
        assert!(Policy::Weighted(0.7).fires(&c, &w));
        assert!(!Policy::Weighted(0.71).fires(&c, &w));
        assert!(Policy::All.fires(&[true; 3], &w));
        assert!(Policy::Weighted(1.0).fires(&[true; 3], &[0.1, 0.1, 0.1]));
        assert!(!Policy::Any.fires(&[false; 3], &w));
    }

    #[test]
    fn empty_and_degenerate_sets() {
        for p in Policy::sweep() {
            assert!(!p.fires(&[], &[]), "{p}");
        }
        // Weights that do not normalise fall back to counting.
        assert!(Policy::Weighted(0.5).fires(&[true, false], &[0.0, 0.0]));
        assert!(!Policy::Weighted(0.6).fires(&[true, false], &[f32::NAN, 0.0]));
        // Normalisation: the same share with weights summing to 0.2.
        assert!(Policy::Weighted(0.5).fires(&[true, false], &[0.1, 0.1]));
    }

    #[test]
    fn parse_round_trips() {
        for p in Policy::sweep() {
            assert_eq!(Policy::parse(&p.to_string()), Some(p));
        }
        assert_eq!(Policy::parse("w0"), None);
        assert_eq!(Policy::parse("w1.5"), None);
        assert_eq!(Policy::parse("most"), None);
    }
}
