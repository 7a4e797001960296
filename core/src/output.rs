//! What the binaries print on stdout. `println!` panics when stdout is a closed pipe (`prep inspect DIR |
//! head`); [`outln!`](crate::outln) returns the error instead, and the binaries treat a broken pipe as
//! the reader having had enough: they stop quietly with success, as `ripgrep` and `ls` do.

/// `writeln!` to stdout, returning `std::io::Result<()>` instead of panicking.
#[macro_export]
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($arg)*)
    }};
}

/// Whether `error` is a write to a pipe whose reader has gone.
pub fn is_broken_pipe(error: &(dyn std::error::Error + 'static)) -> bool {
    error
        .downcast_ref::<std::io::Error>()
        .is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe)
}
