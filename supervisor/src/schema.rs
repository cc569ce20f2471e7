//! `rig schema`: the JSON Schema of a scenario file, made from the config types themselves
//! (their serde attributes and doc comments), so that a TOML editor validates and completes
//! a scenario against it (Taplo / Even Better TOML: a `#:schema <file>` first line); and, from
//! that schema, the key reference `docs/keys.md`, which a test keeps equal to the types.
//!
//! One limit, stated where it applies: a scenario may leave out what its `extends` base or
//! its `[run] params` set gives, while the schema describes the merged scenario the
//! processes read (`rig check --print`), in which every required key is there.

use serde_json::{Map, Value};

use crate::run::FullScenario;

/// The scenario's JSON Schema (draft 2020-12), the bridge's table included.
pub fn scenario_schema() -> Value {
    let mut generator = schemars::generate::SchemaSettings::draft2020_12().into_generator();
    // `[bridge]` is carried as TOML by the scenario type (the rig crate does not know the
    // bridge's); its schema is the bridge's own
    let bridge = generator.subschema_for::<bridge::config::BridgeConfig>();
    let mut root = generator.into_root_schema_for::<FullScenario>().to_value();
    if let Some(props) = root.get_mut("properties").and_then(Value::as_object_mut) {
        props.insert(
            "bridge".to_owned(),
            serde_json::json!({
                "description": "MAVLink bridge (docs/px4.md); absent: no bridge, our loops fly.",
                "anyOf": [bridge.to_value(), { "type": "null" }],
            }),
        );
    }
    root
}

/// One key of the reference.
struct Key {
    path: String,
    kind: String,
    what: String,
}

/// `docs/keys.md`: every key of a scenario, dotted, with its type and its doc comment.
pub fn keys_markdown(schema: &Value) -> String {
    let defs = schema
        .get("$defs")
        .and_then(Value::as_object)
        .cloned()
        .unwrap_or_default();
    let mut keys = Vec::new();
    walk(schema, &defs, "", "", &mut keys, 0);
    let mut out = String::from(
        "# Scenario keys\n\n\
         Every key of a scenario file, as the processes read it (`rig check FILE --print`: the\n\
         `extends` base and the `[run] params` set laid on), with its type and what it is.\n\
         Written by `rig schema --keys > docs/keys.md` from the config types' own doc comments;\n\
         a test fails when this file and the types differ. A key under a `kind` (a reference,\n\
         a turbulence model, a transport) is marked with it. `rig schema` writes the JSON\n\
         Schema itself, for editors.\n\n\
         | key | type | what |\n|---|---|---|\n",
    );
    for k in keys {
        out.push_str(&format!("| `{}` | {} | {} |\n", k.path, k.kind, k.what));
    }
    out
}

/// The schema `s` points to (`$ref` into `$defs` resolved).
fn resolve<'a>(s: &'a Value, defs: &'a Map<String, Value>) -> &'a Value {
    let mut s = s;
    for _ in 0..16 {
        match s
            .get("$ref")
            .and_then(Value::as_str)
            .and_then(|r| r.strip_prefix("#/$defs/"))
            .and_then(|name| defs.get(name))
        {
            Some(next) => s = next,
            None => break,
        }
    }
    s
}

/// The alternatives of `s` (`anyOf` / `oneOf`), or none.
fn alternatives(s: &Value) -> Vec<&Value> {
    ["anyOf", "oneOf"]
        .iter()
        .filter_map(|k| s.get(*k).and_then(Value::as_array))
        .flatten()
        .collect()
}

/// A short type name of `s`: the JSON type(s), a fixed value, or a choice of names.
fn type_name(s: &Value, defs: &Map<String, Value>) -> String {
    let s = resolve(s, defs);
    if let Some(c) = s.get("const") {
        return format!("`{c}`");
    }
    if let Some(e) = s.get("enum").and_then(Value::as_array) {
        let names: Vec<String> = e.iter().map(|v| format!("`{v}`")).collect();
        return names.join(" \\| ");
    }
    let alts = alternatives(s);
    if !alts.is_empty() {
        let mut names: Vec<String> = Vec::new();
        for a in alts {
            let n = type_name(a, defs);
            if n != "null" && !names.contains(&n) {
                names.push(n);
            }
        }
        return names.join(" \\| ");
    }
    match s.get("type") {
        Some(Value::String(t)) if t == "array" => match s.get("items") {
            Some(items) => format!("array of {}", type_name(items, defs)),
            None => match s.get("prefixItems").and_then(Value::as_array) {
                Some(p) => format!(
                    "[{}; {}]",
                    p.first().map_or_else(String::new, |i| type_name(i, defs)),
                    p.len()
                ),
                None => "array".to_owned(),
            },
        },
        Some(Value::String(t)) => t.clone(),
        Some(Value::Array(ts)) => {
            let names: Vec<&str> = ts
                .iter()
                .filter_map(Value::as_str)
                .filter(|t| *t != "null")
                .collect();
            names.join(" \\| ")
        }
        _ => "table".to_owned(),
    }
}

/// The one-line doc of a property: its own description, else its type's.
fn description(prop: &Value, defs: &Map<String, Value>) -> String {
    let own = prop.get("description").and_then(Value::as_str);
    let typed = || {
        let r = resolve(prop, defs);
        r.get("description").and_then(Value::as_str).or_else(|| {
            alternatives(r)
                .into_iter()
                .find_map(|a| resolve(a, defs).get("description").and_then(Value::as_str))
        })
    };
    own.or_else(typed)
        .unwrap_or_default()
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
        // rustdoc's intra-doc links read as plain code here
        .replace("[`", "`")
        .replace("`]", "`")
        .replace('|', "\\|")
}

/// Adds the keys under `s` at `path` (`variant`: the `kind = …` they belong to, if any).
fn walk(
    s: &Value,
    defs: &Map<String, Value>,
    path: &str,
    variant: &str,
    out: &mut Vec<Key>,
    depth: usize,
) {
    if depth > 12 {
        return;
    }
    let s = resolve(s, defs);
    if let Some(props) = s.get("properties").and_then(Value::as_object) {
        // a tagged variant: its `kind` names it for the keys beside it
        let tag = props
            .get("kind")
            .and_then(|k| resolve(k, defs).get("const"))
            .map(|c| format!("(kind = {c}) "));
        let variant = tag.as_deref().unwrap_or(variant);
        for (name, prop) in props {
            let key = if path.is_empty() {
                name.clone()
            } else {
                format!("{path}.{name}")
            };
            let what = format!("{variant}{}", description(prop, defs))
                .trim_end()
                .to_owned();
            if !out.iter().any(|k| k.path == key && k.what == what) {
                out.push(Key {
                    path: key.clone(),
                    kind: type_name(prop, defs),
                    what,
                });
            }
            walk(prop, defs, &key, variant, out, depth + 1);
        }
    }
    for alt in alternatives(s) {
        walk(alt, defs, path, variant, out, depth + 1);
    }
    if let Some(items) = s.get("items") {
        let r = resolve(items, defs);
        if r.get("properties").is_some() || !alternatives(r).is_empty() {
            walk(items, defs, &format!("{path}[]"), variant, out, depth + 1);
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    /// docs/keys.md is the reference the types make: a key added, renamed or documented
    /// anew without regenerating it fails here.
    #[test]
    fn the_key_reference_is_the_types() {
        let want = keys_markdown(&scenario_schema());
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/keys.md");
        let have = std::fs::read_to_string(path).unwrap_or_default();
        assert!(
            have == want,
            "docs/keys.md differs from the config types: run `target/release/rig schema --keys > docs/keys.md`"
        );
    }

    /// Every key of every shipped scenario, as the processes read it, is in the schema
    /// (and so in the reference); a key of the reference is a key the types accept.
    #[test]
    fn every_shipped_key_is_in_the_reference() {
        let reference = keys_markdown(&scenario_schema());
        let keys: std::collections::BTreeSet<&str> = reference
            .lines()
            .filter_map(|l| l.strip_prefix("| `"))
            .filter_map(|l| l.split('`').next())
            .collect();
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs");
        let mut checked = 0;
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_none_or(|x| x != "toml") {
                continue;
            }
            // merged as the processes read it (not validated: a [hosts] scenario is refused
            // by a build without that feature, and its keys are still keys)
            let raw = std::fs::read_to_string(&p).unwrap();
            let text = crate::params::resolve(&raw, &p).unwrap();
            let doc: toml::Table = text.parse().unwrap();
            let mut missing = Vec::new();
            collect(&toml::Value::Table(doc), "", &keys, &mut missing);
            assert!(missing.is_empty(), "{}: {missing:?}", p.display());
            checked += 1;
        }
        assert!(checked >= 8, "{checked} scenarios");
    }

    fn collect(
        v: &toml::Value,
        path: &str,
        keys: &std::collections::BTreeSet<&str>,
        missing: &mut Vec<String>,
    ) {
        match v {
            toml::Value::Table(t) => {
                for (k, v) in t {
                    let key = if path.is_empty() {
                        k.clone()
                    } else {
                        format!("{path}.{k}")
                    };
                    if !keys.contains(key.as_str()) {
                        missing.push(key.clone());
                    }
                    collect(v, &key, keys, missing);
                }
            }
            toml::Value::Array(a) => {
                for v in a.iter().filter(|v| v.is_table()) {
                    collect(v, &format!("{path}[]"), keys, missing);
                }
            }
            _ => {}
        }
    }
}
