//! Where a configuration error is: [`ConfigError`] and the [`Source`] that turns byte
//! spans into `file:line:column`.

use std::ops::Range;

use toml::de::DeTable;
use toml::Spanned;

/// A configuration that could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{path}: cannot read: {source}")]
    Io {
        /// The file.
        path: String,
        /// The operating system's reason.
        source: std::io::Error,
    },
    /// The file is not one a configuration can be read from.
    #[error("{path}: cannot read: {reason}")]
    Unreadable {
        /// The file.
        path: String,
        /// What is wrong, in words for the user.
        reason: String,
    },
    /// The file is not valid TOML.
    #[error("{path}:{line}:{column}: TOML syntax: {message}")]
    Syntax {
        /// The file.
        path: String,
        /// 1-based line.
        line: usize,
        /// 1-based column.
        column: usize,
        /// What is wrong.
        message: String,
    },
    /// The file says something invalid.
    #[error("{path}:{line}:{column}: key `{key}`: {message}")]
    Invalid {
        /// The file.
        path: String,
        /// 1-based line.
        line: usize,
        /// 1-based column.
        column: usize,
        /// Dotted key path (`servo.pd[0].kp`).
        key: String,
        /// What is wrong.
        message: String,
    },
}

/// Characters a terminal acts on or that reorder text (bidirectional overrides, zero-width
/// marks): an error message shows them escaped, never raw.
fn is_hidden(c: char) -> bool {
    c.is_control()
        || matches!(c, '\u{200B}'..='\u{200F}' | '\u{202A}'..='\u{202E}' | '\u{2066}'..='\u{2069}' | '\u{FEFF}')
}

/// `s` with hidden characters escaped and, beyond `max` characters, its middle cut.
fn clean(s: &str, max: usize) -> String {
    let escaped: String = s
        .chars()
        .flat_map(|c| {
            if is_hidden(c) {
                c.escape_unicode().collect::<Vec<_>>()
            } else {
                vec![c]
            }
        })
        .collect();
    let n = escaped.chars().count();
    if n <= max {
        return escaped;
    }
    let head: String = escaped.chars().take(max * 2 / 3).collect();
    let tail: String = escaped.chars().skip(n - max / 3).collect();
    format!(
        "{head} … [{} characters cut] … {tail}",
        n - head.chars().count() - max / 3
    )
}

impl ConfigError {
    /// A value or message as an error may repeat it: hidden characters escaped, at most
    /// 40 characters (a 10 MB value is not echoed whole).
    pub fn quote(s: &str) -> String {
        clean(s, 40)
    }

    /// A whole error message for a terminal or a log: hidden characters escaped, at most
    /// 400 characters.
    pub fn clean_message(s: &str) -> String {
        clean(s, 400)
    }

    /// The line the error points at, if it points at one.
    pub fn line(&self) -> Option<usize> {
        match self {
            ConfigError::Invalid { line, .. } | ConfigError::Syntax { line, .. } => Some(*line),
            ConfigError::Io { .. } | ConfigError::Unreadable { .. } => None,
        }
    }
    /// The key the error names, if any.
    pub fn key(&self) -> Option<&str> {
        match self {
            ConfigError::Invalid { key, .. } => Some(key),
            ConfigError::Io { .. }
            | ConfigError::Unreadable { .. }
            | ConfigError::Syntax { .. } => None,
        }
    }
}

/// Source text plus its name, to turn byte spans into `file:line:column` errors.
pub(crate) struct Source<'a> {
    pub(crate) name: &'a str,
    pub(crate) text: &'a str,
    /// The document with every key's and value's span, to point a check that relates
    /// several keys at the one it names.
    doc: Option<Spanned<DeTable<'a>>>,
    /// What validation found questionable but not wrong, each `file:line:col: key …`.
    warnings: std::cell::RefCell<Vec<String>>,
    /// The optimizers the file may name, each with its `[mpc.<name>]` table.
    optimizers: &'a crate::mpc::Optimizers,
}

/// The built-in optimizers, registered once for every source that names no others.
static BUILTIN: std::sync::LazyLock<crate::mpc::Optimizers> =
    std::sync::LazyLock::new(crate::mpc::builtin);

impl<'a> Source<'a> {
    /// `text` named `name`; the document is parsed here once more, for its spans.
    pub(crate) fn new(name: &'a str, text: &'a str) -> Self {
        Source {
            name,
            text,
            doc: DeTable::parse(text).ok(),
            warnings: Default::default(),
            optimizers: &BUILTIN,
        }
    }

    /// The same source with `optimizers` as the ones the file may name.
    pub(crate) fn with_optimizers(mut self, optimizers: &'a crate::mpc::Optimizers) -> Self {
        self.optimizers = optimizers;
        self
    }

    /// The optimizers the file may name.
    pub(crate) fn optimizers(&self) -> &'a crate::mpc::Optimizers {
        self.optimizers
    }

    /// The span of the value at `key` (`mpc.input[0].horizon`), or where the file says it
    /// is absent: its nearest enclosing table or array element that the file has.
    pub(crate) fn span_of(&self, key: &str) -> Option<Range<usize>> {
        self.locate(key).0
    }

    /// The document with its spans (none where the text is not TOML).
    pub(crate) fn document(&self) -> Option<&DeTable<'a>> {
        self.doc.as_ref().map(|d| d.get_ref())
    }

    /// Whether the file gives `key` itself.
    pub(crate) fn has(&self, key: &str) -> bool {
        self.locate(key).1
    }

    /// The span of `key` or of its nearest present ancestor, and whether it was `key`.
    fn locate(&self, key: &str) -> (Option<Range<usize>>, bool) {
        let Some(doc) = self.doc.as_ref() else {
            return (None, false);
        };
        let mut best = None;
        let mut table: &DeTable<'_> = doc.get_ref();
        let parts: Vec<&str> = key.split('.').collect();
        for (depth, part) in parts.iter().enumerate() {
            let (name, indices) = match part.find('[') {
                Some(i) => (&part[..i], &part[i..]),
                None => (*part, ""),
            };
            let mut here = table.get(name);
            for index in indices.split(['[', ']']).filter(|s| !s.is_empty()) {
                here = here.and_then(|h| h.get_ref().as_array()?.get(index.parse::<usize>().ok()?));
            }
            let Some(v) = here else { break };
            best = Some(v.span());
            if depth + 1 == parts.len() {
                return (best, true);
            }
            match v.get_ref().as_table() {
                Some(t) => table = t,
                None => break,
            }
        }
        (best, false)
    }

    /// Records a warning at `key` (positioned like an error there): the configuration
    /// is valid, and the program says so where it starts.
    pub(crate) fn warn(&self, key: &str, message: impl Into<String>) {
        let w = self.key(key, message).to_string();
        self.warnings.borrow_mut().push(w);
    }

    /// The warnings recorded so far.
    pub(crate) fn warnings(&self) -> Vec<String> {
        self.warnings.borrow().clone()
    }

    /// An error at `key`, positioned by [`Self::span_of`].
    pub(crate) fn key(&self, key: &str, message: impl Into<String>) -> ConfigError {
        self.error(self.span_of(key), key, message)
    }

    pub(crate) fn error(
        &self,
        span: Option<Range<usize>>,
        key: &str,
        message: impl Into<String>,
    ) -> ConfigError {
        let offset = span.map(|s| s.start).unwrap_or(0).min(self.text.len());
        let before = &self.text[..offset];
        let line = before.matches('\n').count() + 1;
        let column = before.rfind('\n').map(|i| offset - i).unwrap_or(offset + 1);
        ConfigError::Invalid {
            path: self.name.to_string(),
            line,
            column,
            key: key.to_string(),
            message: message.into(),
        }
    }
    pub(crate) fn syntax(&self, span: Option<Range<usize>>, message: &str) -> ConfigError {
        match self.error(span, "", message) {
            ConfigError::Invalid {
                path,
                line,
                column,
                message,
                ..
            } => ConfigError::Syntax {
                path,
                line,
                column,
                message,
            },
            other => other,
        }
    }
    /// An error about `key`, at the key itself where the file gives it, else at
    /// `spanned` (the table or element a check had in hand, which names where a missing
    /// key belongs).
    pub(crate) fn at<T>(
        &self,
        spanned: &Spanned<T>,
        key: &str,
        message: impl Into<String>,
    ) -> ConfigError {
        let own = self.has(key).then(|| self.span_of(key)).flatten();
        self.error(own.or(Some(spanned.span())), key, message)
    }
}
