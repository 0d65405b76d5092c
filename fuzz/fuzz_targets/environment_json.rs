#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| fieldcal_fuzz::environment_json(data));
