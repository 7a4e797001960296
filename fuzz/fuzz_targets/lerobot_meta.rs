#![no_main]
// See deltavla_formats::fuzz_targets::lerobot_meta.
libfuzzer_sys::fuzz_target!(|data: &[u8]| deltavla_formats::fuzz_targets::lerobot_meta(data));
