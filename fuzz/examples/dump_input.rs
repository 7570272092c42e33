//! Prints what a fuzz input decodes to, for triage of a crash:
//!
//! ```text
//! cargo run --manifest-path fuzz/Cargo.toml --example dump_input -- auction_book FILE
//! cargo run --manifest-path fuzz/Cargo.toml --example dump_input -- mission_settings FILE
//! cargo run --manifest-path fuzz/Cargo.toml --example dump_input -- weight_file FILE
//! ```

use robocluster_fuzz::book::read_book;
use robocluster_fuzz::bytes::Reader;
use robocluster_fuzz::settings::read_settings;
use robocluster_shared::auction::run_auction;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [target, file] = args.as_slice() else {
        eprintln!("usage: dump_input auction_book|mission_settings|weight_file FILE");
        std::process::exit(2);
    };
    let data = std::fs::read(file).expect("read the input");
    match target.as_str() {
        "auction_book" => {
            let (book, action) = read_book(&mut Reader::new(&data));
            println!("{action:?}\n{book:#?}");
            println!("validate: {:?}", book.validate());
            println!("{:#?}", run_auction(&book, &action));
        }
        "mission_settings" => {
            let mut r = Reader::new(&data);
            let s = read_settings(&mut r);
            println!("{s:#?}\nvalidate: {:?}", s.validate().map(|_| ()));
            println!("seed {}, driver byte {}", r.u64(), r.u8());
        }
        "weight_file" => {
            println!("check: {:?}", robocluster_firmware::format::check(&data));
            if let Some(sealed) = robocluster_fuzz::targets::reseal(&data) {
                println!(
                    "resealed: {:?}",
                    robocluster_firmware::format::check(&sealed)
                );
            }
        }
        other => {
            eprintln!("unknown target {other}");
            std::process::exit(2);
        }
    }
}
