#![no_main]
// See deltavla_formats::fuzz_targets::tf_example_record.
libfuzzer_sys::fuzz_target!(|data: &[u8]| deltavla_formats::fuzz_targets::tf_example_record(data));
