//! Bounded property tests of the parsers that take operator input: no input
//! makes them panic, and what they accept is sane.

use cell_shared::CellConfig;
use cell_supervisor::points::{parse_points, Units};
use proptest::prelude::*;
use std::path::Path;

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    #[test]
    fn point_parser_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..2048)) {
        let _ = parse_points(std::io::Cursor::new(bytes), Units::Metres);
    }

    #[test]
    fn point_parser_on_numberish_text(lines in proptest::collection::vec("[-+0-9eE., \\t#a-z]{0,40}", 0..40)) {
        let text = lines.join("\n");
        if let Ok(set) = parse_points(std::io::Cursor::new(text.into_bytes()), Units::Millimetres) {
            prop_assert!(set.points.len() >= 2);
            prop_assert!(set.points.iter().all(|p| p.iter().all(|c| c.is_finite())));
        }
    }

    #[test]
    fn config_parser_never_panics(text in "\\PC{0,400}") {
        let _ = CellConfig::parse(&text, Path::new("fuzz.toml"));
    }

    #[test]
    fn config_with_one_value_mutated_is_valid_or_named(line in 0usize..200, value in prop_oneof![
        Just("-1.0".to_string()), Just("0".to_string()), Just("nan".to_string()), Just("\"x\"".to_string()),
        Just("1e308".to_string()), Just("[1.0]".to_string()), Just("true".to_string())
    ]) {
        let shipped = std::fs::read_to_string(cell_tests::repo().join("config/cell.toml")).unwrap();
        let lines: Vec<&str> = shipped.lines().collect();
        let i = line % lines.len();
        let Some((key, _)) = lines[i].split_once('=') else { return Ok(()) };
        let mut edited: Vec<String> = lines.iter().map(|l| l.to_string()).collect();
        edited[i] = format!("{key}= {value}");
        match CellConfig::parse(&edited.join("\n"), Path::new("fuzz.toml")) {
            Ok(_) => {}
            Err(e) => {
                let msg = e.to_string();
                prop_assert!(msg.contains("fuzz.toml"), "{msg}");
                prop_assert!(msg.contains(key.trim()), "message does not name {}: {msg}", key.trim());
            }
        }
    }
}
