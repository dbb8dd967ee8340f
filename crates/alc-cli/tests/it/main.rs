//! The `alc` command line's integration tests, in one binary: the CLI end
//! to end against a live server (`cli`), the pose-graph optimisation and
//! consistency commands (`optimize`), and the pictures it draws (`render`).

mod cli;
mod optimize;
mod render;
