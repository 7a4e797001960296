#![no_main]
// See deltavla_formats::fuzz_targets::pytorch_checkpoint.
libfuzzer_sys::fuzz_target!(|data: &[u8]| deltavla_formats::fuzz_targets::pytorch_checkpoint(data));
