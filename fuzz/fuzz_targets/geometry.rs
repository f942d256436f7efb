#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| overlapd::fuzzing::run("geometry", data));
