#![no_main]
// See deltavla_formats::fuzz_targets::ros2_message.
libfuzzer_sys::fuzz_target!(|data: &[u8]| deltavla_formats::fuzz_targets::ros2_message(data));
