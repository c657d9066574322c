//! Point-set files: the ordered points a job is made from.
//!
//! Two layouts, told apart line by line: CSV (`x,y,z`, an optional header as
//! the first content line) and whitespace-separated `x y z` as CAD exports
//! write it. `#` starts a comment anywhere on a line; blank lines are skipped;
//! a UTF-8 byte-order mark and CRLF line ends are accepted. Values are metres
//! unless [`Units::Millimetres`] is given.
//!
//! Decisions:
//! - Input is read line by line through a bounded reader: a line longer than
//!   [`MAX_LINE_BYTES`] is refused without reading the rest of it, and the
//!   file is refused at the [`MAX_POINTS`]+1-th point line (or after
//!   [`MAX_LINES`] lines of any kind), so time and memory stay bounded
//!   whatever the file holds.
//! - In metres, any |coordinate| above [`MM_SUSPECT_M`] (1 m, several times
//!   the whole workspace) is taken for millimetres passed without
//!   `--units mm` and refused with that hint, rather than failing later as
//!   "out of reach".
//! - Consecutive duplicates (closer than [`DUPLICATE_TOLERANCE_M`]) are
//!   dropped and counted in [`PointSet::dropped_duplicates`]: CAD exports
//!   repeat the joint of two entities, and a zero-length step carries no
//!   direction. A file that collapses to one point is refused.
//! - Every error names the 1-based line and what is wrong; the whole file is
//!   refused on the first error, nothing is guessed.
//!
//! The error messages are what `cellctl` prints.

use nalgebra::Vector3;
use std::io::{self, BufRead};
use std::path::{Path, PathBuf};

/// Longest accepted line, without its line end [bytes].
pub const MAX_LINE_BYTES: usize = 1024;
/// Larger point-set files are refused before a byte is read.
pub const MAX_FILE_BYTES: u64 = 128 << 20;
/// Most point lines a file may hold.
pub const MAX_POINTS: usize = 1_000_000;
/// Most lines of any kind (comments, blanks, points) a file may hold.
pub const MAX_LINES: usize = 4 * MAX_POINTS;
/// In metres, a |coordinate| above this looks like millimetres [m].
pub const MM_SUSPECT_M: f64 = 1.0;
/// Consecutive points closer than this are duplicates [m].
pub const DUPLICATE_TOLERANCE_M: f64 = 1e-12;

/// Units of the numbers in a point-set file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Units {
    #[default]
    Metres,
    Millimetres,
}

impl Units {
    /// Metres per file unit.
    pub fn scale(self) -> f64 {
        match self {
            Units::Metres => 1.0,
            Units::Millimetres => 1e-3,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Units::Metres => "m",
            Units::Millimetres => "mm",
        }
    }
}

impl std::str::FromStr for Units {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "m" | "metres" | "meters" => Ok(Units::Metres),
            "mm" | "millimetres" | "millimeters" => Ok(Units::Millimetres),
            _ => Err(format!("unknown units '{s}' (valid: m, mm)")),
        }
    }
}

/// A parsed point set, in metres.
#[derive(Debug, Clone, PartialEq)]
pub struct PointSet {
    /// The points in file order, consecutive duplicates removed [m].
    pub points: Vec<Vector3<f64>>,
    /// Consecutive duplicate points that were dropped.
    pub dropped_duplicates: usize,
    /// The first content line was a header and was skipped.
    pub header: bool,
    /// Lines read.
    pub lines: usize,
}

/// Why a point-set file was refused. Lines and columns are 1-based.
#[derive(Debug, thiserror::Error)]
pub enum PointsError {
    /// The file could not be opened.
    #[error("cannot open point file {}: {source}", path.display())]
    Open { path: PathBuf, source: io::Error },
    /// Reading failed part-way.
    #[error("line {line}: read failed: {source}")]
    Read { line: usize, source: io::Error },
    /// A line is not UTF-8 text (a binary file, or another encoding).
    #[error("line {line}: not UTF-8 text (is this a point file?)")]
    NotText { line: usize },
    /// A line is longer than [`MAX_LINE_BYTES`].
    #[error("line {line}: longer than {MAX_LINE_BYTES} bytes")]
    LineTooLong { line: usize },
    /// More than [`MAX_POINTS`] point lines.
    #[error("line {line}: more than {MAX_POINTS} points; thin the point set (the enhancement adds resolution)")]
    TooManyPoints { line: usize },
    /// More than [`MAX_LINES`] lines.
    #[error("more than {MAX_LINES} lines")]
    TooManyLines,
    /// No points at all: empty, or only comments and blank lines.
    #[error("no points: the file is empty or holds only comments and blank lines")]
    Empty,
    /// Exactly one point: no path to follow.
    #[error("line {line}: the only point; a path needs at least two distinct points")]
    SinglePoint { line: usize },
    /// Several points, all at the same place.
    #[error(
        "all {count} points are identical ({:.6}, {:.6}, {:.6}) m; a path needs at least two distinct points",
        .x_m[0], .x_m[1], .x_m[2]
    )]
    AllIdentical { count: usize, x_m: [f64; 3] },
    /// A line has other than three fields.
    #[error("line {line}: expected 3 columns (x, y, z), found {found}")]
    ColumnCount { line: usize, found: usize },
    /// A field is not a number.
    #[error("line {line}: column {column} ({}) '{field}' is not a number", axis(.column))]
    NonNumeric {
        line: usize,
        column: usize,
        field: String,
    },
    /// A field is NaN or infinite.
    #[error("line {line}: column {column} ({}) is '{field}'; coordinates must be finite", axis(.column))]
    NonFinite {
        line: usize,
        column: usize,
        field: String,
    },
    /// A value in metres is implausibly large: millimetres without `--units mm`.
    #[error(
        "line {line}: column {column} ({}) = {value} m is beyond {MM_SUSPECT_M} m: looks like millimetres, pass --units mm",
        axis(.column)
    )]
    LooksLikeMillimetres {
        line: usize,
        column: usize,
        value: f64,
    },
}

/// Axis name of a 1-based column.
fn axis(column: &usize) -> &'static str {
    ["x", "y", "z"]
        .get(column.wrapping_sub(1))
        .copied()
        .unwrap_or("?")
}

/// A field quoted in a message, cut to a readable length.
fn quote(field: &str) -> String {
    const MAX: usize = 40;
    if field.chars().count() <= MAX {
        field.to_owned()
    } else {
        let cut: String = field.chars().take(MAX).collect();
        format!("{cut}...")
    }
}

/// What [`read_line_bounded`] found.
enum LineRead {
    Eof,
    Line,
    TooLong,
}

/// Reads one line (without `\n`) into `buf`, keeping at most `max` bytes: a
/// longer line is reported without reading its remainder.
fn read_line_bounded(r: &mut impl BufRead, buf: &mut Vec<u8>, max: usize) -> io::Result<LineRead> {
    buf.clear();
    let mut any = false;
    loop {
        let avail = match r.fill_buf() {
            Ok(b) => b,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e),
        };
        if avail.is_empty() {
            return Ok(if any { LineRead::Line } else { LineRead::Eof });
        }
        any = true;
        let (take, done) = match avail.iter().position(|&b| b == b'\n') {
            Some(i) => (i, true),
            None => (avail.len(), false),
        };
        if buf.len() + take > max {
            return Ok(LineRead::TooLong);
        }
        buf.extend_from_slice(&avail[..take]);
        r.consume(if done { take + 1 } else { take });
        if done {
            return Ok(LineRead::Line);
        }
    }
}

/// Parses a point set from `text_reader` (see the module comment for the format).
pub fn parse_points(mut text_reader: impl BufRead, units: Units) -> Result<PointSet, PointsError> {
    let mut buf = Vec::with_capacity(MAX_LINE_BYTES + 2);
    let mut collected = Collected::default();
    let mut line = 0usize;
    while let Some(text) = next_line(&mut text_reader, &mut buf, &mut line)? {
        let content = text.split('#').next().unwrap_or("").trim();
        if !content.is_empty() {
            collected.content_line(content, line, units)?;
        }
    }
    collected.finish(line)
}

/// The next line as text, counted in `line`, without its line end or a
/// leading byte-order mark; `None` at the end of the input.
fn next_line<'b>(
    r: &mut impl BufRead,
    buf: &'b mut Vec<u8>,
    line: &mut usize,
) -> Result<Option<&'b str>, PointsError> {
    // One byte of slack for a '\r' before the '\n'.
    match read_line_bounded(r, buf, MAX_LINE_BYTES + 1) {
        Ok(LineRead::Eof) => return Ok(None),
        Ok(LineRead::Line) => {}
        Ok(LineRead::TooLong) => return Err(PointsError::LineTooLong { line: *line + 1 }),
        Err(source) => {
            return Err(PointsError::Read {
                line: *line + 1,
                source,
            })
        }
    }
    *line += 1;
    let line = *line;
    if line > MAX_LINES {
        return Err(PointsError::TooManyLines);
    }
    if buf.last() == Some(&b'\r') {
        buf.pop();
    }
    if buf.len() > MAX_LINE_BYTES {
        return Err(PointsError::LineTooLong { line });
    }
    let text = std::str::from_utf8(buf).map_err(|_| PointsError::NotText { line })?;
    Ok(Some(if line == 1 {
        text.trim_start_matches('\u{feff}')
    } else {
        text
    }))
}

/// What the lines read so far hold.
#[derive(Default)]
struct Collected {
    points: Vec<Vector3<f64>>,
    dropped_duplicates: usize,
    point_lines: usize,
    first_point_line: usize,
    header: bool,
    seen_content: bool,
}

impl Collected {
    /// Takes in a line's content (comment cut, trimmed, not empty): the
    /// header, or a point.
    fn content_line(
        &mut self,
        content: &str,
        line: usize,
        units: Units,
    ) -> Result<(), PointsError> {
        let fields: Vec<&str> = if content.contains(',') {
            content.split(',').map(str::trim).collect()
        } else {
            content.split_whitespace().collect()
        };
        let first_content = !self.seen_content;
        self.seen_content = true;
        if first_content && fields.len() == 3 && fields.iter().all(|f| f.parse::<f64>().is_err()) {
            self.header = true;
            return Ok(());
        }
        let xyz = point(&fields, line, units)?;
        self.point_lines += 1;
        if self.point_lines > MAX_POINTS {
            return Err(PointsError::TooManyPoints { line });
        }
        if self.point_lines == 1 {
            self.first_point_line = line;
        }
        let p = Vector3::from(xyz);
        match self.points.last() {
            Some(last) if (p - last).norm() <= DUPLICATE_TOLERANCE_M => {
                self.dropped_duplicates += 1
            }
            _ => self.points.push(p),
        }
        Ok(())
    }

    /// The point set of a file of `lines` lines, if it makes a path.
    fn finish(self, lines: usize) -> Result<PointSet, PointsError> {
        match (self.point_lines, self.points.len()) {
            (0, _) => Err(PointsError::Empty),
            (1, _) => Err(PointsError::SinglePoint {
                line: self.first_point_line,
            }),
            (count, 1) => Err(PointsError::AllIdentical {
                count,
                x_m: self.points[0].into(),
            }),
            _ => Ok(PointSet {
                points: self.points,
                dropped_duplicates: self.dropped_duplicates,
                header: self.header,
                lines,
            }),
        }
    }
}

/// A point line's three fields as coordinates in metres.
fn point(fields: &[&str], line: usize, units: Units) -> Result<[f64; 3], PointsError> {
    if fields.len() != 3 {
        return Err(PointsError::ColumnCount {
            line,
            found: fields.len(),
        });
    }
    let mut xyz = [0.0; 3];
    for (i, field) in fields.iter().enumerate() {
        let column = i + 1;
        let value: f64 = field.parse().map_err(|_| PointsError::NonNumeric {
            line,
            column,
            field: quote(field),
        })?;
        if !value.is_finite() {
            return Err(PointsError::NonFinite {
                line,
                column,
                field: quote(field),
            });
        }
        if units == Units::Metres && value.abs() > MM_SUSPECT_M {
            return Err(PointsError::LooksLikeMillimetres {
                line,
                column,
                value,
            });
        }
        xyz[i] = value * units.scale();
    }
    Ok(xyz)
}

/// Opens and parses a point-set file; open errors name the path. A regular
/// file only: a FIFO, a device or a socket could block the reader forever
/// or never end, so it is refused
/// before it is read; the open itself never waits (`O_NONBLOCK`), and the
/// type is checked on the opened file, not on the name.
pub fn load_points(path: &Path, units: Units) -> Result<PointSet, PointsError> {
    use std::os::unix::fs::OpenOptionsExt;
    let open_error = |source| PointsError::Open {
        path: path.to_owned(),
        source,
    };
    let file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(path)
        .map_err(open_error)?;
    let meta = file.metadata().map_err(open_error)?;
    if !meta.is_file() {
        let what = if meta.is_dir() {
            "is a directory"
        } else {
            "is not a regular file (a FIFO, socket or device): give a file"
        };
        return Err(open_error(io::Error::new(
            io::ErrorKind::InvalidInput,
            what,
        )));
    }
    parse_points(io::BufReader::with_capacity(1 << 16, file), units)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Cursor, Read};

    fn parse(text: &str) -> Result<PointSet, PointsError> {
        parse_points(Cursor::new(text.as_bytes().to_vec()), Units::Metres)
    }

    fn err(text: &str) -> String {
        parse(text).expect_err("should be refused").to_string()
    }

    #[test]
    fn a_fifo_is_refused_without_blocking() {
        let dir = std::env::temp_dir().join(format!("points-fifo-{}", std::process::id()));
        let _ = std::fs::create_dir_all(&dir);
        let fifo = dir.join("f.fifo");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: valid NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let e = load_points(&fifo, Units::Metres).unwrap_err().to_string();
        let _ = std::fs::remove_dir_all(&dir);
        assert!(e.contains("not a regular file"), "{e}");
    }

    #[test]
    fn csv_with_header_and_comments() {
        let set = parse("# a helix\nx_m,y_m,z_m\n0.001, 0.0, -0.05  # start\n\n0.002,0.001,-0.051\r\n0.003,0.002,-0.052").unwrap();
        assert!(set.header);
        assert_eq!(set.points.len(), 3);
        assert_eq!(set.points[2], Vector3::new(0.003, 0.002, -0.052));
        assert_eq!(set.lines, 6);
    }

    #[test]
    fn whitespace_millimetres() {
        let text = "\u{feff}# CAD export, mm\n1.0 2.0 -50.0\n\t2.0   3.0\t-51.0\n";
        let set = parse_points(Cursor::new(text), Units::Millimetres).unwrap();
        assert!(!set.header);
        assert!((set.points[0] - Vector3::new(0.001, 0.002, -0.05)).norm() < 1e-15);
        assert_eq!(set.points.len(), 2);
    }

    #[test]
    fn consecutive_duplicates_are_dropped_and_counted() {
        let set =
            parse("0,0,-0.05\n0,0,-0.05\n0.001,0,-0.05\n0.001,0,-0.05\n0.001,0,-0.05\n0,0,-0.05\n")
                .unwrap();
        assert_eq!(set.points.len(), 3);
        assert_eq!(set.dropped_duplicates, 3);
    }

    #[test]
    fn empty_file() {
        assert!(err("").contains("no points"));
        assert!(err("# only a comment\n\n   \n").contains("no points"));
        assert!(err("x,y,z\n").contains("no points"));
    }

    #[test]
    fn single_point() {
        let e = err("# one\n0.001,0,-0.05\n");
        assert!(e.contains("line 2") && e.contains("at least two"), "{e}");
    }

    #[test]
    fn all_points_identical() {
        let e = err("0.001,0,-0.05\n0.001,0,-0.05\n0.001,0,-0.05\n");
        assert!(e.contains("all 3 points are identical"), "{e}");
    }

    #[test]
    fn nan_and_inf() {
        for bad in ["NaN", "inf", "-inf", "infinity"] {
            let e = err(&format!("0,0,-0.05\n0.001,{bad},-0.05\n"));
            assert!(
                e.contains("line 2") && e.contains("column 2 (y)") && e.contains("finite"),
                "{e}"
            );
        }
    }

    #[test]
    fn non_numeric_field() {
        let e = err("0,0,-0.05\n0.001,abc,-0.05\n");
        assert!(
            e.contains("line 2") && e.contains("'abc' is not a number"),
            "{e}"
        );
        let e = err("0,0,-0.05\n0.001,,-0.05\n");
        assert!(e.contains("line 2") && e.contains("column 2"), "{e}");
        // A header is only accepted as the first content line.
        let e = err("0,0,-0.05\nx,y,z\n");
        assert!(e.contains("line 2") && e.contains("'x'"), "{e}");
        // Not a header: some fields are numbers.
        let e = err("x,0,0\n0,0,-0.05\n");
        assert!(e.contains("line 1"), "{e}");
        let long = "9".repeat(30) + "z" + &"9".repeat(30);
        assert!(err(&format!("0,0,{long}\n")).contains("..."));
    }

    #[test]
    fn wrong_column_count() {
        let e = err("0,0,-0.05\n0.001,0\n");
        assert!(e.contains("line 2") && e.contains("found 2"), "{e}");
        let e = err("0 0 -0.05 1\n");
        assert!(e.contains("line 1") && e.contains("found 4"), "{e}");
        let e = err("0,0,-0.05,\n");
        assert!(e.contains("found 4"), "{e}");
    }

    #[test]
    fn line_too_long() {
        let ok = format!(
            "0,0,-0.05 #{}\n0.001,0,-0.05\n",
            "c".repeat(MAX_LINE_BYTES - 11)
        );
        assert!(parse(&ok).is_ok());
        let bad = format!("0,0,-0.05\n0.001,0,-0.05 #{}\n", "c".repeat(MAX_LINE_BYTES));
        let e = err(&bad);
        assert!(
            e.contains("line 2") && e.contains("longer than 1024"),
            "{e}"
        );
        // A line end of CRLF does not count against the limit.
        let crlf = format!(
            "0,0,-0.05 #{}\r\n0.001,0,-0.05\r\n",
            "c".repeat(MAX_LINE_BYTES - 11)
        );
        assert!(parse(&crlf).is_ok());
    }

    /// An endless line: the reader must give up after the limit, not read it all.
    struct Endless {
        served: usize,
    }
    impl Read for Endless {
        fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
            buf.fill(b'1');
            self.served += buf.len();
            Ok(buf.len())
        }
    }

    #[test]
    fn endless_line_is_refused_in_bounded_memory() {
        let mut src = io::BufReader::with_capacity(4096, Endless { served: 0 });
        let e = parse_points(&mut src, Units::Metres).unwrap_err();
        assert!(matches!(e, PointsError::LineTooLong { line: 1 }));
        assert!(src.get_ref().served <= 8192);
    }

    /// Generates `n` point lines on the fly, never holding the file.
    struct ManyPoints {
        n: usize,
        i: usize,
        pending: Vec<u8>,
    }
    impl Read for ManyPoints {
        fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
            if self.pending.is_empty() {
                if self.i >= self.n {
                    return Ok(0);
                }
                self.pending = format!("{} 0 -0.05\n", self.i as f64 * 1e-7).into_bytes();
                self.i += 1;
            }
            let k = self.pending.len().min(buf.len());
            buf[..k].copy_from_slice(&self.pending[..k]);
            self.pending.drain(..k);
            Ok(k)
        }
    }

    #[test]
    fn a_million_points_is_the_limit() {
        let src = io::BufReader::new(ManyPoints {
            n: MAX_POINTS + 5,
            i: 0,
            pending: Vec::new(),
        });
        let e = parse_points(src, Units::Metres).unwrap_err();
        assert!(
            matches!(e, PointsError::TooManyPoints { line } if line == MAX_POINTS + 1),
            "{e}"
        );
        assert!(e.to_string().contains("more than 1000000 points"));
        let src = io::BufReader::new(ManyPoints {
            n: MAX_POINTS,
            i: 0,
            pending: Vec::new(),
        });
        assert_eq!(
            parse_points(src, Units::Metres).unwrap().points.len(),
            MAX_POINTS
        );
    }

    #[test]
    fn millimetres_without_units() {
        let e = err("0,0,-50\n1,0,-50\n");
        assert!(
            e.contains("line 1") && e.contains("looks like millimetres, pass --units mm"),
            "{e}"
        );
        assert!(parse_points(Cursor::new("0,0,-50\n1,0,-50\n"), Units::Millimetres).is_ok());
    }

    #[test]
    fn binary_input() {
        let e = parse_points(
            Cursor::new(vec![0x30, 0x2c, 0xff, 0xfe, b'\n']),
            Units::Metres,
        )
        .unwrap_err();
        assert!(
            e.to_string().contains("line 1") && e.to_string().contains("UTF-8"),
            "{e}"
        );
    }

    #[test]
    fn missing_file_names_the_path() {
        let e = load_points(Path::new("/nonexistent/helix.csv"), Units::Metres)
            .unwrap_err()
            .to_string();
        assert!(e.contains("/nonexistent/helix.csv"), "{e}");
        let e = load_points(Path::new("/"), Units::Metres)
            .unwrap_err()
            .to_string();
        assert!(e.contains("directory"), "{e}");
    }

    #[test]
    fn units_parse() {
        assert_eq!("mm".parse::<Units>(), Ok(Units::Millimetres));
        assert_eq!("m".parse::<Units>(), Ok(Units::Metres));
        assert!("inch".parse::<Units>().is_err());
    }
}
