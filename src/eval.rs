//! Open-loop evaluation: per dataset and method tables.
