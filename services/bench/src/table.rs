//! The table of figures: rows that the figures' types provide, printed as
//! text (the terminal) or Markdown (docs/performance.md).

/// One line of the table. Sub-rows of a figure start with two spaces.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub name: String,
    pub cell: String,
    pub baseline: String,
    /// Cell over baseline; `Some(NaN)` when it has a ratio that could not be
    /// computed (shown as `n/a`), `None` when it has none.
    pub ratio: Option<f64>,
    pub goal: Option<String>,
    pub met: Option<bool>,
}

impl Row {
    pub fn new(
        name: impl Into<String>,
        cell: impl Into<String>,
        baseline: impl Into<String>,
    ) -> Row {
        Row {
            name: name.into(),
            cell: cell.into(),
            baseline: baseline.into(),
            ratio: None,
            goal: None,
            met: None,
        }
    }

    /// A row with a ratio column; `None` (no baseline to divide by) shows as `n/a`.
    pub fn ratio(mut self, r: Option<f64>) -> Row {
        self.ratio = Some(r.unwrap_or(f64::NAN));
        self
    }

    pub fn goal(mut self, goal: impl Into<String>, met: bool) -> Row {
        self.goal = Some(goal.into());
        self.met = Some(met);
        self
    }
}

/// What a figure shows in the table.
pub trait Figure {
    fn rows(&self) -> Vec<Row>;
    /// Lines printed under the table: counts and context behind the rows.
    fn notes(&self) -> Vec<String> {
        Vec::new()
    }
}

/// A whole table: a heading line, the rows, the notes under them.
#[derive(Debug, Clone, Default)]
pub struct Table {
    pub heading: Option<String>,
    pub rows: Vec<Row>,
    pub notes: Vec<String>,
}

impl Table {
    pub fn of(figures: &[&dyn Figure]) -> Table {
        let mut t = Table::default();
        for f in figures {
            t.rows.extend(f.rows());
            t.notes.extend(f.notes());
        }
        t
    }

    pub fn text(&self) -> String {
        let mut out = String::new();
        if let Some(h) = &self.heading {
            out += &format!("{h}\n\n");
        }
        if self.rows.is_empty() {
            for n in &self.notes {
                out += &format!("{n}\n");
            }
            return out;
        }
        out += &format!(
            "{:<44} {:>16} {:>16} {:>9} {:>14} {:>4}\n",
            "figure", "cell", "baseline", "ratio", "goal", "met"
        );
        out += &format!("{}\n", "-".repeat(108));
        for r in &self.rows {
            out += &format!(
                "{:<44} {:>16} {:>16} {:>9} {:>14} {:>4}\n",
                r.name,
                r.cell,
                r.baseline,
                ratio(r.ratio),
                r.goal.as_deref().unwrap_or(""),
                met(r.met)
            );
        }
        if !self.notes.is_empty() {
            out += "\n";
            for n in &self.notes {
                out += &format!("{n}\n");
            }
        }
        out
    }

    pub fn markdown(&self) -> String {
        let mut out = String::new();
        if let Some(h) = &self.heading {
            out += &format!("{}\n\n", md(h));
        }
        out += "| figure | cell | baseline | ratio | goal | met |\n";
        out += "|---|--:|--:|--:|--:|:-:|\n";
        for r in &self.rows {
            // Markdown drops leading spaces: sub-rows get an ellipsis.
            let name = match r.name.strip_prefix("  ") {
                Some(sub) => format!("… {sub}"),
                None => r.name.clone(),
            };
            out += &format!(
                "| {} | {} | {} | {} | {} | {} |\n",
                md(&name),
                md(&r.cell),
                md(&r.baseline),
                ratio(r.ratio),
                md(r.goal.as_deref().unwrap_or("")),
                met(r.met)
            );
        }
        if !self.notes.is_empty() {
            // As printed: some notes are aligned columns.
            out += "\n```text\n";
            for n in &self.notes {
                out += &format!("{n}\n");
            }
            out += "```\n";
        }
        out
    }
}

/// Escapes what Markdown would read as a cell boundary.
fn md(s: &str) -> String {
    s.replace('|', "\\|")
}

fn ratio(r: Option<f64>) -> String {
    match r {
        None => String::new(),
        Some(x) if x.is_finite() => format!("{x:.2}x"),
        Some(_) => "n/a".into(),
    }
}

fn met(m: Option<bool>) -> &'static str {
    match m {
        None => "",
        Some(true) => "yes",
        Some(false) => "NO",
    }
}

/// Nanoseconds as microseconds, `-` when not a number.
pub fn us(ns: f64) -> String {
    if ns.is_finite() {
        format!("{:.2} us", ns / 1e3)
    } else {
        "-".into()
    }
}

/// A share (0..1) as a percentage, `-` when not a number.
pub fn pct(x: f64) -> String {
    if x.is_finite() {
        format!("{:.3} %", x * 100.0)
    } else {
        "-".into()
    }
}

/// A value as JSON text (lists and optional counts in the notes).
pub fn js<T: serde::Serialize + ?Sized>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_and_markdown_have_the_same_columns() {
        let t = Table {
            heading: Some("machine".into()),
            rows: vec![
                Row::new("1 figure", "1.00 us", "2.00 us")
                    .ratio(Some(0.5))
                    .goal("<= 1.25x", true),
                Row::new("  sub-row", "", "").ratio(None),
                Row::new("  plain", "x", ""),
            ],
            notes: vec!["a note".into()],
        };
        let text = t.text();
        assert!(text.contains("0.50x"), "{text}");
        assert!(text.contains("n/a"), "{text}");
        assert!(text.lines().any(|l| l.ends_with(" yes")), "{text}");
        let md = t.markdown();
        assert!(
            md.contains("| 1 figure | 1.00 us | 2.00 us | 0.50x | <= 1.25x | yes |"),
            "{md}"
        );
        assert!(md.contains("| … sub-row |  |  | n/a |  |  |"), "{md}");
        assert!(md.contains("| … plain | x |  |  |  |  |"), "{md}");
        assert!(md.ends_with("```text\na note\n```\n"), "{md}");
    }
}
