#![no_main]
// See deltavla_formats::fuzz_targets::image_frame.
libfuzzer_sys::fuzz_target!(|data: &[u8]| deltavla_formats::fuzz_targets::image_frame(data));
