//! The CSV files of a recording: a header, then rows of cells; errors name the file, line and
//! field.

use super::SourceError;
use std::path::Path;

/// A CSV file's header names, then each row's 1-based line number and cells.
pub(crate) type Table = (Vec<String>, Vec<(usize, Vec<String>)>);

pub(crate) fn read_table(path: &Path) -> Result<Table, SourceError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| SourceError::File { path: path.to_path_buf(), why: e.to_string() })?;
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
    let Some((_, head)) = lines.next() else {
        return Err(SourceError::File { path: path.to_path_buf(), why: "empty: no header".into() });
    };
    let names: Vec<String> = head.split(',').map(|s| s.trim().to_string()).collect();
    let mut rows = Vec::new();
    for (i, l) in lines {
        let cells: Vec<String> = l.split(',').map(|s| s.trim().to_string()).collect();
        if cells.len() != names.len() {
            return Err(SourceError::Line {
                path: path.to_path_buf(),
                line: i + 1,
                why: format!("{} fields, the header has {}", cells.len(), names.len()),
            });
        }
        rows.push((i + 1, cells));
    }
    Ok((names, rows))
}

/// A finite number in `cell`, or `None` for an empty cell.
pub(crate) fn number(path: &Path, line: usize, field: &str, cell: &str) -> Result<Option<f64>, SourceError> {
    if cell.is_empty() {
        return Ok(None);
    }
    let bad = |why: &str| SourceError::Field {
        path: path.to_path_buf(),
        line,
        field: field.to_string(),
        value: cell.to_string(),
        why: why.to_string(),
    };
    let x: f64 = cell.parse().map_err(|_| bad("not a number"))?;
    if !x.is_finite() {
        return Err(bad("not finite"));
    }
    Ok(Some(x))
}

/// Strictly increasing times: an equal or earlier time names its line.
pub(crate) fn check_increasing(
    path: &Path,
    line: usize,
    prev: Option<f64>,
    t: f64,
) -> Result<(), SourceError> {
    match prev {
        Some(p) if t <= p => Err(SourceError::Field {
            path: path.to_path_buf(),
            line,
            field: "t".into(),
            value: t.to_string(),
            why: format!("{} the previous row's {p}", if t == p { "repeats" } else { "is before" }),
        }),
        _ => Ok(()),
    }
}
