//! The binary's command line: clap's argument types and their mapping onto
//! the library's requests. Nothing here decides what is valid beyond the
//! shape of the arguments; the requests check their own values.

pub mod args;
pub mod bench;
pub mod evaluate;
pub mod simulate;
pub mod sweep;
pub mod train;
