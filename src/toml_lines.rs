//! Where a key sits in TOML text: the line of a byte offset, of a dotted
//! `section.key`, and of a key in the N-th `[[array]]` table. Recipes and
//! study files use them to name the line of an error.

/// The 1-based line of byte `offset`.
pub fn line_of_offset(text: &str, offset: usize) -> usize {
    text[..offset.min(text.len())].matches('\n').count() + 1
}

/// The 1-based line on which `section.key` is assigned, by scanning table
/// headers and `key =` lines (recipes are flat two-level TOML).
pub fn find_key_line(text: &str, field: &str) -> Option<usize> {
    let (section, key) = field.rsplit_once('.').unwrap_or(("", field));
    let mut current = String::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if let Some(header) = line.strip_prefix('[').and_then(|l| l.split(']').next()) {
            current = header.trim().to_owned();
        } else if current == section {
            if let Some((k, _)) = line.split_once('=') {
                if k.trim().trim_matches('"') == key {
                    return Some(i + 1);
                }
            }
        }
    }
    None
}

/// The 1-based line of `key` in the `index`-th `[[array]]` table (or of that
/// table's header when the key is not written there).
pub fn find_line_in_table_array(text: &str, array: &str, index: usize, key: &str) -> Option<usize> {
    let header = format!("[[{array}]]");
    let mut seen = 0;
    let mut header_line = None;
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.starts_with('[') {
            if header_line.is_some() {
                return header_line;
            }
            if line.replace(' ', "") == header {
                if seen == index {
                    header_line = Some(i + 1);
                }
                seen += 1;
            }
        } else if header_line.is_some() && line.split_once('=').is_some_and(|(k, _)| k.trim().trim_matches('"') == key) {
            return Some(i + 1);
        }
    }
    header_line
}
