//! The `/docs` page: the OpenAPI document rendered once as plain HTML (no script, nothing
//! fetched), so a person can read the HTTP API in a browser; the JSON stays at
//! `/docs/openapi.json` for tools.

use std::fmt::Write;

use serde_json::Value;

/// HTML of the whole API reference for `openapi` (an OpenAPI 3 document).
pub fn render(openapi: &Value) -> String {
    let mut out = String::with_capacity(64 * 1024);
    let info = &openapi["info"];
    let title = text(&info["title"]);
    let _ = write!(
        out,
        "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\">\
         <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\
         <title>{t}</title><style>{STYLE}</style></head><body><main>\
         <h1>{t} <small>{v}</small></h1><p>{d}</p>\
         <p><a href=\"/docs/openapi.json\">OpenAPI document (JSON)</a></p>",
        t = escape(&title),
        v = escape(&text(&info["version"])),
        d = escape(&text(&info["description"])),
    );
    out.push_str("<h2>Endpoints</h2>");
    if let Some(paths) = openapi["paths"].as_object() {
        for (path, item) in paths {
            let shared = item["parameters"].as_array().map_or(&[][..], Vec::as_slice);
            for (method, op) in item.as_object().into_iter().flatten() {
                if METHODS.contains(&method.as_str()) {
                    operation(&mut out, path, method, op, shared);
                }
            }
        }
    }
    out.push_str("<h2>Schemas</h2>");
    if let Some(schemas) = openapi["components"]["schemas"].as_object() {
        for (name, schema) in schemas {
            schema_section(&mut out, name, schema);
        }
    }
    out.push_str("</main></body></html>");
    out
}

const STYLE: &str =
    "body{font:15px/1.5 system-ui,sans-serif;margin:0;background:#fafafa;color:#222}\
main{max-width:60rem;margin:auto;padding:1rem 2rem}h1 small{color:#777;font-weight:normal}\
section{background:#fff;border:1px solid #ddd;border-radius:6px;padding:.5rem 1rem;margin:1rem 0}\
.m{display:inline-block;min-width:4rem;font-weight:bold;text-transform:uppercase}\
.get{color:#1a7f37}.post{color:#0969da}.delete{color:#cf222e}.put,.patch{color:#9a6700}\
code{font:13px ui-monospace,monospace}table{border-collapse:collapse;width:100%}\
td,th{text-align:left;border-top:1px solid #eee;padding:.2rem .5rem;vertical-align:top}";

/// The keys of an OpenAPI path item that are operations (the others, such as `parameters`, are
/// shared by them).
const METHODS: [&str; 8] = [
    "get", "put", "post", "delete", "options", "head", "patch", "trace",
];

fn operation(out: &mut String, path: &str, method: &str, op: &Value, shared: &[Value]) {
    let _ = write!(
        out,
        "<section><h3><span class=\"m {m}\">{m}</span> <code>{p}</code></h3><p>{s}</p>",
        m = escape(method),
        p = escape(path),
        s = escape(&text(&op["summary"])),
    );
    if let Some(d) = op["description"].as_str() {
        let _ = write!(out, "<p>{}</p>", escape(d));
    }
    let own = op["parameters"].as_array().map_or(&[][..], Vec::as_slice);
    if !shared.is_empty() || !own.is_empty() {
        out.push_str("<table><tr><th>parameter</th><th>in</th><th>type</th><th></th></tr>");
        for p in shared.iter().chain(own) {
            let _ = write!(
                out,
                "<tr><td><code>{}</code></td><td>{}</td><td>{}</td><td>{}</td></tr>",
                escape(&text(&p["name"])),
                escape(&text(&p["in"])),
                type_html(&p["schema"]),
                escape(&text(&p["description"])),
            );
        }
        out.push_str("</table>");
    }
    if let Some(content) = op["requestBody"]["content"].as_object() {
        for (mime, body) in content {
            let _ = write!(
                out,
                "<p>Body <code>{}</code>: {}</p>",
                escape(mime),
                type_html(&body["schema"])
            );
        }
    }
    if let Some(responses) = op["responses"].as_object() {
        out.push_str("<table><tr><th>status</th><th>answer</th></tr>");
        for (code, r) in responses {
            let what = match r["$ref"].as_str() {
                Some(reference) => escape(ref_name(reference)),
                None => {
                    let mut s = escape(&text(&r["description"]));
                    for body in r["content"].as_object().into_iter().flatten().map(|c| c.1) {
                        let _ = write!(s, " {}", type_html(&body["schema"]));
                    }
                    s
                }
            };
            let _ = write!(out, "<tr><td>{}</td><td>{what}</td></tr>", escape(code));
        }
        out.push_str("</table>");
    }
    out.push_str("</section>");
}

fn schema_section(out: &mut String, name: &str, schema: &Value) {
    let _ = write!(
        out,
        "<section id=\"schema-{n}\"><h3><code>{n}</code></h3>",
        n = escape(name)
    );
    if let Some(d) = schema["description"].as_str() {
        let _ = write!(out, "<p>{}</p>", escape(d));
    }
    properties(out, schema);
    out.push_str("</section>");
}

fn properties(out: &mut String, schema: &Value) {
    let Some(props) = schema["properties"].as_object() else {
        return;
    };
    let required: Vec<&str> = schema["required"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(Value::as_str)
        .collect();
    out.push_str("<table><tr><th>field</th><th>type</th><th>description</th></tr>");
    for (field, p) in props {
        let mark = if required.contains(&field.as_str()) {
            " <b>required</b>"
        } else {
            ""
        };
        let _ = write!(
            out,
            "<tr><td><code>{}</code>{mark}</td><td>{}</td><td>{}",
            escape(field),
            type_html(p),
            escape(&text(&p["description"])),
        );
        if p["type"] == "object" && p["properties"].is_object() {
            properties(out, p);
        }
        out.push_str("</td></tr>");
    }
    out.push_str("</table>");
}

/// A schema's type in a few words, references as links to their section.
fn type_html(schema: &Value) -> String {
    if let Some(reference) = schema["$ref"].as_str() {
        let n = escape(ref_name(reference));
        return format!("<a href=\"#schema-{n}\"><code>{n}</code></a>");
    }
    let kind = text(&schema["type"]);
    let mut s = match kind.as_str() {
        "array" => format!("array of {}", type_html(&schema["items"])),
        "object" if schema["additionalProperties"].is_object() => {
            format!("map to {}", type_html(&schema["additionalProperties"]))
        }
        "" => "any".to_string(),
        k => escape(k),
    };
    if let Some(f) = schema["format"].as_str() {
        let _ = write!(s, " ({})", escape(f));
    }
    if let Some(values) = schema["enum"].as_array() {
        let names: Vec<String> = values.iter().map(|v| escape(&text(v))).collect();
        let _ = write!(s, ": {}", names.join(", "));
    }
    s
}

fn ref_name(reference: &str) -> &str {
    reference.rsplit('/').next().unwrap_or(reference)
}

/// A JSON value as display text (strings without quotes, absent as empty).
fn text(v: &Value) -> String {
    match v {
        Value::Null => String::new(),
        Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '&' => out.push_str("&amp;"),
            '"' => out.push_str("&quot;"),
            c => out.push(c),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn page_lists_every_path_and_schema_and_escapes_text() {
        let doc: Value = serde_json::from_str(super::super::http::OPENAPI_JSON).unwrap();
        let html = render(&doc);
        assert!(html.starts_with("<!doctype html>"));
        for path in doc["paths"].as_object().unwrap().keys() {
            assert!(
                html.contains(&format!("<code>{}</code>", escape(path))),
                "{path}"
            );
        }
        for name in doc["components"]["schemas"].as_object().unwrap().keys() {
            assert!(html.contains(&format!("id=\"schema-{name}\"")), "{name}");
        }
        assert!(!html.contains("<script"));
        assert!(
            !html.contains(">parameters</span>"),
            "a path's parameters read as a method"
        );
        assert!(html.contains("<code>page_token</code></td><td>query</td>"));
        assert!(html.contains("<code>object_id</code></td><td>path</td>"));
        let tricky = serde_json::json!({"info": {"title": "<b>&"}, "paths": {}});
        assert!(render(&tricky).contains("&lt;b&gt;&amp;"));
    }
}
