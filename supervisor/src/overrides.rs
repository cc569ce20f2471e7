//! `--set key=value`: a scenario's keys overridden from the command line (and by an
//! experiment's cases), laid on the file's TOML before it is resolved and validated, so a
//! value is typed and checked exactly as if the file had it.

use anyhow::{Context, Result, anyhow, bail};

/// One override: a dotted key (`wind.enabled`, `outer.psmc.swarm_size`) and its value.
#[derive(Debug, Clone, PartialEq)]
pub struct Set {
    /// Dotted key; every part but the last names a table.
    pub key: String,
    /// The value, typed as TOML.
    pub value: toml::Value,
}

impl Set {
    /// `key=value`: the value read as a TOML value (`5`, `2.5`, `true`, `"text"`, `[1, 2]`,
    /// `{ a = 1 }`); a bare word that is not TOML (`psmc`, `lockstep`) is taken as a string.
    /// Used as clap's value parser, hence the `String` error.
    pub fn parse(arg: &str) -> Result<Self, String> {
        let Some((key, value)) = arg.split_once('=') else {
            return Err(format!("`{arg}`: expected key=value"));
        };
        let key = key.trim();
        if key.is_empty() || key.split('.').any(|p| p.trim().is_empty()) {
            return Err(format!("`{arg}`: the key `{key}` has an empty part"));
        }
        let value = value.trim();
        let value = match format!("v = {value}").parse::<toml::Table>() {
            Ok(mut t) => t.remove("v").ok_or_else(|| format!("`{arg}`: no value"))?,
            Err(_) if !value.is_empty() => toml::Value::String(value.to_owned()),
            Err(e) => return Err(format!("`{arg}`: {e}")),
        };
        Ok(Self {
            key: key.to_owned(),
            value,
        })
    }
}

impl std::fmt::Display for Set {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} = {}", self.key, self.value)
    }
}

/// Sets `dotted` in `doc` to `value`, creating the tables on the way.
pub fn set(doc: &mut toml::Table, dotted: &str, value: toml::Value) -> Result<()> {
    let parts: Vec<&str> = dotted.split('.').collect();
    let Some((last, path)) = parts.split_last() else {
        bail!("empty key");
    };
    let mut t = doc;
    for p in path {
        t = t
            .entry((*p).to_owned())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .ok_or_else(|| anyhow!("`{p}` in `{dotted}` is not a table"))?;
    }
    t.insert((*last).to_owned(), value);
    Ok(())
}

/// A scenario's text with `sets` laid on it, in order (a later one wins), and a comment line
/// per override at its top; the text unchanged without any. (Resolving a parameter set
/// rewrites the text without its comments: `rig run` records the overrides in `config.toml`'s
/// header itself.)
pub fn apply(text: &str, sets: &[Set]) -> Result<String> {
    if sets.is_empty() {
        return Ok(text.to_owned());
    }
    let mut doc: toml::Table = text
        .parse()
        .context("parsing the scenario to lay --set on it")?;
    let mut head = String::new();
    for s in sets {
        set(&mut doc, &s.key, s.value.clone()).with_context(|| format!("--set {s}"))?;
        head.push_str(&format!("# --set {s}\n"));
    }
    Ok(head + &toml::to_string(&doc).context("writing the scenario with its overrides")?)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn values_are_typed_as_toml_and_bare_words_are_strings() {
        let v = |a: &str| Set::parse(a).unwrap().value;
        assert_eq!(v("run.duration_s=5"), toml::Value::Integer(5));
        assert_eq!(v("run.duration_s = 2.5"), toml::Value::Float(2.5));
        assert_eq!(v("wind.enabled=true"), toml::Value::Boolean(true));
        assert_eq!(
            v("outer.controller=psmc"),
            toml::Value::String("psmc".into())
        );
        assert_eq!(v("run.name=\"a b\""), toml::Value::String("a b".into()));
        assert_eq!(
            v("wind.phase_rad=[0.0, 1.0, 2.0]").as_array().map(Vec::len),
            Some(3)
        );
        assert_eq!(
            Set::parse("run.name=a=b").unwrap().value.as_str(),
            Some("a=b")
        );
        assert!(Set::parse("no-equals").is_err());
        assert!(Set::parse("a..b=1").is_err());
        assert!(Set::parse("=1").is_err());
        assert!(Set::parse("a=").is_err());
    }

    #[test]
    fn overrides_land_in_order_and_are_named_at_the_top() {
        let text = "[run]\nname = \"x\"\n[wind]\nenabled = false\n";
        let sets = [
            Set::parse("wind.enabled=true").unwrap(),
            Set::parse("run.name=y").unwrap(),
            Set::parse("run.name=z").unwrap(),
            Set::parse("estimator.kind=eskf").unwrap(),
        ];
        let out = apply(text, &sets).unwrap();
        assert!(out.starts_with("# --set wind.enabled = true\n"), "{out}");
        let doc: toml::Table = out.parse().unwrap();
        assert_eq!(doc["wind"]["enabled"].as_bool(), Some(true));
        assert_eq!(doc["run"]["name"].as_str(), Some("z"));
        assert_eq!(doc["estimator"]["kind"].as_str(), Some("eskf"));
        assert_eq!(apply(text, &[]).unwrap(), text);
        // a key through a value that is not a table is named
        let e = apply(text, &[Set::parse("run.name.x=1").unwrap()]).unwrap_err();
        assert!(
            format!("{e:#}").contains("`name` in `run.name.x` is not a table"),
            "{e:#}"
        );
    }
}
