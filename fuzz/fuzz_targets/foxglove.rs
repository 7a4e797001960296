#![no_main]
// See deltavla_formats::fuzz_targets::foxglove_message.
libfuzzer_sys::fuzz_target!(|data: &[u8]| deltavla_formats::fuzz_targets::foxglove_message(data));
