//! A scan of a scenario's text before the TOML parser sees it. The parser keeps about 200
//! bytes for every value and 1 KB for every key, so 4 MiB of one array or of keys costs it
//! hundreds of megabytes before any check could refuse them. The scan counts, outside strings
//! and comments, the arrays' elements, the keys and the nesting, and refuses past the limits in
//! [`super::limits`] (sized there to admit every scenario the other limits admit).

use super::limits::{MAX_ARRAY_LEN, MAX_KEYS, MAX_NESTING};

/// Why a text was refused: the key it happened in (`table.key`), its line and the limit.
#[derive(Debug, PartialEq)]
pub(super) struct TooLarge {
    pub(super) key: String,
    pub(super) line: usize,
    pub(super) msg: String,
}

struct Scan<'a> {
    b: &'a [u8],
    at: usize,
    line: usize,
    /// The last table header and key at the top level, for the message.
    table: String,
    key: String,
    keys: usize,
    /// Arrays (true) and inline tables (false) open around the scan, with their commas so far.
    open: Vec<(bool, usize)>,
    /// After a top-level `key =`, until the line ends outside any array or inline table.
    in_value: bool,
}

/// Refuses a text that would cost the parser more than the limits allow; lets through anything
/// else, valid TOML or not (the parser says what is wrong with it).
pub(super) fn scan(text: &str) -> Result<(), TooLarge> {
    let mut s =
        Scan { b: text.as_bytes(), at: 0, line: 1, table: String::new(), key: String::new(), keys: 0, open: Vec::new(), in_value: false };
    let mut line_start = 0;
    while let Some(&c) = s.b.get(s.at) {
        s.at += 1;
        match c {
            b'\n' => {
                s.line += 1;
                line_start = s.at;
                s.in_value &= !s.open.is_empty();
            }
            b'#' => s.comment(),
            b'"' | b'\'' => s.string(c),
            b'[' if s.open.is_empty() && !s.in_value => s.header()?,
            b'[' | b'{' => s.push(c == b'[')?,
            b']' | b'}' => {
                s.open.pop();
            }
            b',' => s.comma()?,
            b'=' if s.open.is_empty() && !s.in_value => {
                s.key = String::from_utf8_lossy(&s.b[line_start..s.at - 1]).trim().to_string();
                s.in_value = true;
                s.count_key()?;
            }
            b'=' if s.open.last().is_some_and(|o| !o.0) => s.count_key()?,
            _ => {}
        }
    }
    Ok(())
}

impl Scan<'_> {
    fn refuse(&self, msg: String) -> TooLarge {
        let key = match (self.table.is_empty(), self.key.is_empty()) {
            (true, _) => self.key.clone(),
            (false, true) => self.table.clone(),
            (false, false) => format!("{}.{}", self.table, self.key),
        };
        TooLarge { key: crate::net::printable(&key, 60), line: self.line, msg }
    }

    fn comment(&mut self) {
        while self.b.get(self.at).is_some_and(|&c| c != b'\n') {
            self.at += 1;
        }
    }

    /// Skips a string opened by `q` (its first quote already read): basic strings take
    /// backslash escapes, literal ones do not; tripled quotes make it multi-line.
    fn string(&mut self, q: u8) {
        let multi = self.b.get(self.at..self.at + 2) == Some(&[q, q]);
        if multi {
            self.at += 2;
        }
        while let Some(&c) = self.b.get(self.at) {
            self.at += 1;
            match c {
                // A line-ending backslash continues only a multi-line string; in a single-line
                // one the parser refuses the text there.
                b'\\' if q == b'"' && (multi || self.b.get(self.at) != Some(&b'\n')) => {
                    if self.b.get(self.at) == Some(&b'\n') {
                        self.line += 1;
                    }
                    // A backslash may be the text's last byte.
                    self.at = (self.at + 1).min(self.b.len());
                }
                b'\n' if multi => self.line += 1,
                // A single-line string cannot hold a newline: the parser refuses the text there.
                b'\n' => {
                    self.at -= 1;
                    return;
                }
                c if c == q && (!multi || self.b.get(self.at..self.at + 2) == Some(&[q, q])) => {
                    self.at += if multi { 2 } else { 0 };
                    return;
                }
                _ => {}
            }
        }
    }

    /// `[table]` or `[[array of tables]]`: a key of its own.
    fn header(&mut self) -> Result<(), TooLarge> {
        let start = self.at;
        while let Some(&c) = self.b.get(self.at) {
            match c {
                b'"' | b'\'' => {
                    self.at += 1;
                    self.string(c);
                }
                b']' | b'\n' => break,
                _ => self.at += 1,
            }
        }
        let name = String::from_utf8_lossy(&self.b[start..self.at]);
        self.table = name.trim_start_matches('[').trim().to_string();
        self.key.clear();
        self.count_key()
    }

    fn push(&mut self, array: bool) -> Result<(), TooLarge> {
        if self.open.len() >= MAX_NESTING {
            return Err(self.refuse(format!("arrays and inline tables nested more than {MAX_NESTING} deep, the limit")));
        }
        self.open.push((array, 0));
        Ok(())
    }

    /// Elements are at least the commas between them, so counting commas never refuses an
    /// array of at most the limit.
    fn comma(&mut self) -> Result<(), TooLarge> {
        let Some(top) = self.open.last_mut() else { return Ok(()) };
        top.1 += 1;
        if top.0 && top.1 > MAX_ARRAY_LEN {
            return Err(self.refuse(format!("an array of more than {MAX_ARRAY_LEN} elements, the limit")));
        }
        Ok(())
    }

    fn count_key(&mut self) -> Result<(), TooLarge> {
        self.keys += 1;
        if self.keys > MAX_KEYS {
            return Err(self.refuse(format!("more than {MAX_KEYS} keys and table headers, the limit")));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn list(n: usize, item: &str) -> String {
        vec![item; n].join(",")
    }

    #[test]
    fn every_shipped_scenario_and_the_largest_arrays_the_limits_admit_pass() {
        for f in ["paper-energy", "paper-theory", "faults-lockstep", "faults-realtime", "faults-os"] {
            let text = std::fs::read_to_string(format!("{}/scenarios/{f}.toml", env!("CARGO_MANIFEST_DIR"))).unwrap();
            assert_eq!(scan(&text), Ok(()), "{f}");
        }
        // The complete graph of 1,000 players, with a trailing comma; H of n = 2,000 rows.
        assert_eq!(scan(&format!("[graph]\nedges = [{},]\n", list(MAX_ARRAY_LEN, "[1, 2]"))), Ok(()));
        let row = format!("[{}]", list(2000, "0"));
        assert_eq!(scan(&format!("[game]\nH = [\n{}\n]\n", list(2000, &row))), Ok(()));
        assert_eq!(scan(&format!("faults = [{}]\n", list(2000, "{at = 1, kind = \"pause\", target = [1, 2]}"))), Ok(()));
    }

    #[test]
    fn what_strings_and_comments_hold_is_not_counted() {
        let commas = ",".repeat(MAX_ARRAY_LEN + 1);
        let brackets = "[".repeat(MAX_NESTING + 1);
        for text in [
            format!("a = [\"{commas}\", '{brackets}']\n"),
            format!("a = [1, # {commas} {brackets}\n 2]\n"),
            format!("a = \"\"\"\n{commas}\n\\\"\"\" {brackets}\"\"\"\nb = '''{brackets}\n'''\n"),
            format!("[\"{brackets}\"]\n\"k = {commas}\" = 1\n"),
        ] {
            assert_eq!(scan(&text), Ok(()), "{text}");
        }
        // Texts that end inside a string (the first found by the proptests): no panic.
        for text in [r#"[""''"""\"#, r#"a = "\"#, "a = '''", r#"[""#, r#"a = """x\"#] {
            assert_eq!(scan(text), Ok(()), "{text}");
        }
    }

    #[test]
    fn each_limit_is_refused_naming_the_key_and_the_line() {
        let long = format!("[game]\nkind = \"cournot\"\n# a comment, [\nmarginal_cost = [\n{}]\n", list(MAX_ARRAY_LEN + 2, "1"));
        let e = scan(&long).unwrap_err();
        assert_eq!((e.key.as_str(), e.line), ("game.marginal_cost", 5));
        assert!(e.msg.contains(&format!("more than {MAX_ARRAY_LEN} elements")), "{}", e.msg);
        let deep = format!("x = {}1{}\n", "[".repeat(MAX_NESTING + 1), "]".repeat(MAX_NESTING + 1));
        assert!(scan(&deep).unwrap_err().msg.contains(&format!("nested more than {MAX_NESTING} deep")));
        let inline = format!("[extra]\nt = {{{}}}\n", (0..MAX_KEYS).map(|i| format!("k{i} = 1")).collect::<Vec<_>>().join(", "));
        let e = scan(&inline).unwrap_err();
        assert_eq!((e.key.as_str(), e.line), ("extra.t", 2));
        let headers = "[[faults]]\n".repeat(MAX_KEYS + 1);
        let e = scan(&headers).unwrap_err();
        assert_eq!((e.key.as_str(), e.line), ("faults", MAX_KEYS + 1));
        assert!(e.msg.contains(&format!("more than {MAX_KEYS} keys")), "{}", e.msg);
    }
}
