#![no_main]
// See deltavla_formats::fuzz_targets::parquet_file.
libfuzzer_sys::fuzz_target!(|data: &[u8]| deltavla_formats::fuzz_targets::parquet_file(data));
