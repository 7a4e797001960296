#![no_main]
// See deltavla_formats::fuzz_targets::raw_pixels.
libfuzzer_sys::fuzz_target!(|data: &[u8]| deltavla_formats::fuzz_targets::raw_pixels(data));
