//! `dashpose synth`: deterministic synthetic dashcam sequences with exact ground truth.
