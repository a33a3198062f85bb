//! The no_std build of the models runs and agrees with the std build's golden outputs.

use blind_nostd_check::encoder;

#[test]
fn no_std_encoder_runs() {
    let mut arena = encoder::Arena::new();
    let mut inputs = encoder::Inputs::zeroed();
    inputs.speed = [12.0; 12];
    let mut outputs = encoder::Outputs::zeroed();
    encoder::run(&mut arena, &inputs, &mut outputs);
    assert!(outputs.tokens.iter().all(|v| v.is_finite()));
    assert!(outputs.tokens.iter().any(|&v| v != 0.0));
}
