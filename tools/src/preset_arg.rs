//! `--preset` on every command: the library's [`Preset`], parsed by name, with each preset's
//! description in `--help`.

use candle_dprompt::Preset;
use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};

/// The value parser of a `--preset` flag.
pub fn parser() -> impl TypedValueParser<Value = Preset> {
    PossibleValuesParser::new(
        Preset::ALL.map(|p| PossibleValue::new(p.name()).help(p.description())),
    )
    .try_map(|name: String| name.parse::<Preset>())
}
