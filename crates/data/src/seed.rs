//! The project's seed mixer and string hash ([`geom::seed`]), re-exported where the data crate's
//! users have always found them.

pub use geom::seed::{hash_str, mix};
