//! Workers: the claim loop, lease heartbeats and compute threads that own the pipeline.
