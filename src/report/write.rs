//! The report's files: Markdown, one CSV per table, and a self-contained
//! HTML page (inline SVG figures, inline CSS, no script, no external
//! resource).

use anyhow::{Context, Result};

use super::figures::Figure;
use super::tables::Table;

/// Everything a report holds, ready to write.
pub struct Doc<'a> {
    pub source: String,
    pub runs: usize,
    pub groups: usize,
    pub notes: &'a [String],
    pub tables: &'a [Table],
    /// Each figure with its SVG text.
    pub figures: &'a [(Figure, String)],
}

/// A table as CSV (header row, then the rows).
pub fn csv(t: &Table) -> Result<Vec<u8>> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(&t.header).context("cannot write CSV")?;
    for r in &t.rows {
        w.write_record(r).context("cannot write CSV")?;
    }
    w.into_inner().context("cannot write CSV")
}

fn md_cell(s: &str) -> String {
    s.replace('|', "\\|")
}

const NO_DATA: &str = "No data for this table: none of the runs has what it needs.";

/// The Markdown report (figures as PNG links under `figures/`).
pub fn markdown(d: &Doc) -> String {
    let mut s = String::new();
    s.push_str("# macacc report\n\n");
    s.push_str(&format!(
        "Made by `macacc report` from {} run directories ({} groups) under `{}`. Every table is also in \
         `tables/<name>.csv`; every figure in `figures/<name>.png` and `.svg`.\n\n",
        d.runs, d.groups, d.source
    ));
    if !d.notes.is_empty() {
        s.push_str("## Notes\n\n");
        for n in d.notes {
            s.push_str(&format!("- {}\n", md_cell(n)));
        }
        s.push('\n');
    }
    for t in d.tables {
        s.push_str(&format!("## {}\n\n{}\n\n", t.title, t.caption));
        if t.rows.is_empty() {
            s.push_str(&format!("*{NO_DATA}*\n\n"));
            continue;
        }
        s.push_str(&format!(
            "| {} |\n",
            t.header
                .iter()
                .map(|h| md_cell(h))
                .collect::<Vec<_>>()
                .join(" | ")
        ));
        s.push_str(&format!("|{}\n", "---|".repeat(t.header.len())));
        for r in &t.rows {
            s.push_str(&format!(
                "| {} |\n",
                r.iter().map(|c| md_cell(c)).collect::<Vec<_>>().join(" | ")
            ));
        }
        s.push_str(&format!("\n(`tables/{}.csv`)\n\n", t.id));
    }
    s.push_str("## Figures\n\n");
    if d.figures.is_empty() {
        s.push_str("*No figures: no run has a training curve or an evaluation.*\n");
    }
    for (f, _) in d.figures {
        s.push_str(&format!(
            "### {}\n\n![{}](figures/{}.png)\n\n{}\n\n",
            f.title, f.title, f.id, f.caption
        ));
    }
    s
}

/// Escape text for HTML content and attribute values.
pub fn esc(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            c => o.push(c),
        }
    }
    o
}

/// An SVG document made fit to inline: the XML declaration (if any) and
/// the namespace attribute (HTML does not need it, and it keeps the page
/// free of any URL) removed.
fn inline_svg(svg: &str) -> String {
    let s = match svg.find("<svg") {
        Some(i) => &svg[i..],
        None => svg,
    };
    s.replacen(" xmlns=\"http://www.w3.org/2000/svg\"", "", 1)
}

const CSS: &str = "body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}\
table{border-collapse:collapse;margin:1em 0;font-size:0.9em}\
th,td{border:1px solid #bbb;padding:0.25em 0.5em;text-align:left;vertical-align:top}\
th{background:#eee}td.n{text-align:right}\
figure{margin:1.5em 0}figcaption{font-size:0.9em;color:#444;max-width:900px}\
svg{max-width:100%;height:auto}.nodata{font-style:italic;color:#666}";

/// The self-contained HTML report.
pub fn html(d: &Doc) -> String {
    let mut s = String::new();
    s.push_str("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n");
    s.push_str("<title>macacc report</title>\n");
    s.push_str(&format!(
        "<style>{CSS}</style>\n</head>\n<body>\n<h1>macacc report</h1>\n"
    ));
    s.push_str(&format!(
        "<p>Made by <code>macacc report</code> from {} run directories ({} groups) under <code>{}</code>.</p>\n",
        d.runs,
        d.groups,
        esc(&d.source)
    ));
    if !d.notes.is_empty() {
        s.push_str("<h2>Notes</h2>\n<ul>\n");
        for n in d.notes {
            s.push_str(&format!("<li>{}</li>\n", esc(n)));
        }
        s.push_str("</ul>\n");
    }
    for t in d.tables {
        s.push_str(&format!(
            "<section id=\"{}\">\n<h2>{}</h2>\n<p>{}</p>\n",
            esc(&t.id),
            esc(&t.title),
            esc(&t.caption)
        ));
        if t.rows.is_empty() {
            s.push_str(&format!(
                "<p class=\"nodata\">{}</p>\n</section>\n",
                esc(NO_DATA)
            ));
            continue;
        }
        s.push_str("<table>\n<thead><tr>");
        for h in &t.header {
            s.push_str(&format!("<th>{}</th>", esc(h)));
        }
        s.push_str("</tr></thead>\n<tbody>\n");
        for r in &t.rows {
            s.push_str("<tr>");
            for c in r {
                // Numbers right-aligned, text left.
                if c.parse::<f64>().is_ok() || c == "-" {
                    s.push_str(&format!("<td class=\"n\">{}</td>", esc(c)));
                } else {
                    s.push_str(&format!("<td>{}</td>", esc(c)));
                }
            }
            s.push_str("</tr>\n");
        }
        s.push_str("</tbody>\n</table>\n</section>\n");
    }
    s.push_str("<h2>Figures</h2>\n");
    if d.figures.is_empty() {
        s.push_str(
            "<p class=\"nodata\">No figures: no run has a training curve or an evaluation.</p>\n",
        );
    }
    for (f, svg) in d.figures {
        s.push_str(&format!(
            "<figure id=\"fig-{}\">\n{}\n<figcaption>{}</figcaption>\n</figure>\n",
            esc(&f.id),
            inline_svg(svg),
            esc(&f.caption)
        ));
    }
    s.push_str("</body>\n</html>\n");
    s
}
