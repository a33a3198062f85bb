//! The AEB trigger evaluation.
