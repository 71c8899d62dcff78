//! Service configuration: flags and environment of `serve`, `worker` and `migrate`.
