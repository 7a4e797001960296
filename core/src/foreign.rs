//! Calls into other people's parsers on user files. A dependency that panics on a corrupt file (the
//! `parquet` crate does on some, found by fuzzing) must not take the run down with a backtrace: the
//! panic becomes an error the caller words (naming the file and episode), and the panic hook stays quiet
//! for it. Panics anywhere else still print as usual.

use std::cell::Cell;
use std::panic::{catch_unwind, AssertUnwindSafe};

thread_local! {
    static GUARDED: Cell<bool> = const { Cell::new(false) };
}

/// Installs a panic hook that is silent for panics inside [`guarded`] (they are reported as errors) and
/// the default hook otherwise. The binaries call it once at start.
pub fn install_panic_hook() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        if !GUARDED.with(Cell::get) {
            default(info);
        }
    }));
}

/// Runs `parse`; a panic inside it comes back as `Err` with the panic's message.
pub fn guarded<T>(parse: impl FnOnce() -> T) -> Result<T, String> {
    let outer = GUARDED.with(|g| g.replace(true));
    let result = catch_unwind(AssertUnwindSafe(parse));
    GUARDED.with(|g| g.set(outer));
    result.map_err(|payload| {
        payload
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "a panic without a message".into())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_panic_inside_becomes_its_message_and_the_flag_is_restored() {
        assert_eq!(guarded(|| 7).unwrap(), 7);
        let err =
            guarded(|| -> u8 { panic!("Decoder for dict should have been set") }).unwrap_err();
        assert_eq!(err, "Decoder for dict should have been set");
        assert!(!GUARDED.with(Cell::get));
    }
}
