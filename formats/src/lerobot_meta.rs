//! LeRobot's path templates (`meta/info.json`'s `data_path` and `video_path`, Python format strings such as
//! `data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`), formatted the way Python's
//! `str.format` does for the integer fields LeRobot uses.

/// The widest field a template may ask for: LeRobot's own use at most 6 digits; a width from a damaged or
/// hostile `info.json` (`{episode_index:0999999999d}`) would otherwise allocate that many bytes.
pub const MAX_FIELD_WIDTH: usize = 32;

/// Formats `template`, replacing each `{name}` / `{name:0Nd}` / `{name:Nd}` with the value of `name` in
/// `values` (zero- or space-padded to width N). An unclosed brace, an unknown field or a width over
/// [`MAX_FIELD_WIDTH`] is an error naming the template.
pub fn format_template(template: &str, values: &[(&str, u64)]) -> Result<String, String> {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .ok_or_else(|| format!("unclosed '{{' in '{template}'"))?
            + open;
        let field = &rest[open + 1..close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        let value = values
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| *v)
            .ok_or_else(|| format!("unknown field '{name}' in '{template}'"))?;
        let digits = spec.trim_end_matches('d').trim_start_matches('0');
        let width: usize = if digits.is_empty() {
            0
        } else {
            digits
                .parse()
                .ok()
                .filter(|w| *w <= MAX_FIELD_WIDTH)
                .ok_or_else(|| {
                    format!("field width '{spec}' in '{template}' is not a number up to {MAX_FIELD_WIDTH}")
                })?
        };
        if spec.starts_with('0') {
            out.push_str(&format!("{value:0width$}"));
        } else {
            out.push_str(&format!("{value:width$}"));
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn widths_are_bounded() {
        let values = [("episode_index", 7)];
        assert_eq!(
            format_template("e_{episode_index:06d}", &values).as_deref(),
            Ok("e_000007")
        );
        assert_eq!(
            format_template("e_{episode_index:3d}", &values).as_deref(),
            Ok("e_  7")
        );
        let err = format_template("e_{episode_index:0999999999d}", &values).unwrap_err();
        assert!(err.contains("field width"), "{err}");
        let err = format_template("e_{episode_index:0x}", &values).unwrap_err();
        assert!(err.contains("field width"), "{err}");
    }
}
