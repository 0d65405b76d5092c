//! Workspace integration tests: one binary, one module per area (ripgrep style).

mod analyze;
mod damaged;
mod interop;
mod plain_bag;
mod recorder;
mod service;
