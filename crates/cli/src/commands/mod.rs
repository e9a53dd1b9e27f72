//! One module per subcommand; each parses its arguments, calls the libraries and prints `key: value` lines.

pub mod crf;
pub mod eval_seg;
pub mod eval_traj;
pub mod info;
pub mod synth;
