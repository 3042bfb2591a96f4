//! The store's object-file decoder on arbitrary bytes. The CRC stops most inputs early, so
//! seed the corpus with real object files (`<data_dir>/objects/*.sa6dobj`) for depth.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = sa6d::store::format::decode(data);
});
