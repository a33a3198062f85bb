//! Open-loop metrics: top-k minADE, minFDE, miss rate.
