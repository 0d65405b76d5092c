#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| fieldcal_fuzz::cdr_messages(data));
