//! Operational endpoints: liveness, readiness (a database round trip), Prometheus metrics (HTTP
//! counters of this process plus queue counts from the database, which cover every worker of every
//! process), the OpenAPI document and a self-contained docs page that renders it offline.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::sync::Mutex;
use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::http::{header, StatusCode};
use axum::middleware::Next;
use axum::response::{Html, IntoResponse, Response};
use axum::Json;

use super::error::{ApiError, ErrorBody};
use super::views::HealthView;
use super::AppState;

/// (method, route template, status) of a request series.
type SeriesKey = (String, String, u16);

/// Requests served by this process, by route template and status: (count, summed seconds).
#[derive(Debug, Default)]
pub struct HttpMetrics {
    by_route: Mutex<BTreeMap<SeriesKey, (u64, f64)>>,
}

impl HttpMetrics {
    fn record(&self, method: &str, route: &str, status: u16, seconds: f64) {
        let mut map = self.by_route.lock().unwrap_or_else(|p| p.into_inner());
        let entry = map
            .entry((method.to_string(), route.to_string(), status))
            .or_insert((0, 0.0));
        entry.0 += 1;
        entry.1 += seconds;
    }
}

/// Middleware: counts every request under its route template (never the raw path, which would
/// make one series per job id).
pub async fn track_requests(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_string())
        .unwrap_or_else(|| "unmatched".into());
    let method = req.method().as_str().to_string();
    let start = Instant::now();
    let response = next.run(req).await;
    state.http.record(
        &method,
        &route,
        response.status().as_u16(),
        start.elapsed().as_secs_f64(),
    );
    response
}

/// Liveness: the process answers.
#[utoipa::path(get, path = "/healthz", tag = "ops", responses((status = 200, body = HealthView)))]
pub async fn healthz() -> Json<HealthView> {
    Json(HealthView {
        status: "ok".into(),
    })
}

/// Readiness: the database answers.
#[utoipa::path(get, path = "/readyz", tag = "ops",
    responses((status = 200, body = HealthView), (status = 503, body = ErrorBody)))]
pub async fn readyz(State(state): State<AppState>) -> Result<Json<HealthView>, ApiError> {
    state.store.ping().await?;
    Ok(Json(HealthView {
        status: "ready".into(),
    }))
}

/// Prometheus text exposition.
#[utoipa::path(get, path = "/metrics", tag = "ops",
    responses((status = 200, content_type = "text/plain", body = String)))]
pub async fn metrics(State(state): State<AppState>) -> Result<Response, ApiError> {
    let stats = state.store.stats().await?;
    let mut out = String::new();
    out.push_str(
        "# HELP dashpose_jobs Jobs in the database by status.\n# TYPE dashpose_jobs gauge\n",
    );
    for (status, n) in &stats.jobs_by_status {
        let _ = writeln!(out, "dashpose_jobs{{status=\"{status}\"}} {n}");
    }
    out.push_str(
        "# HELP dashpose_tasks Tasks in the database by state.\n# TYPE dashpose_tasks gauge\n",
    );
    for (s, n) in &stats.tasks_by_state {
        let _ = writeln!(out, "dashpose_tasks{{state=\"{s}\"}} {n}");
    }
    out.push_str("# HELP dashpose_http_requests_total Requests served by this process.\n");
    out.push_str("# TYPE dashpose_http_requests_total counter\n");
    let map = state
        .http
        .by_route
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .clone();
    for ((method, route, status), (n, _)) in &map {
        let _ = writeln!(
            out,
            "dashpose_http_requests_total{{method=\"{method}\",route=\"{route}\",status=\"{status}\"}} {n}"
        );
    }
    out.push_str("# HELP dashpose_http_request_seconds_sum Summed request time.\n");
    out.push_str("# TYPE dashpose_http_request_seconds_sum counter\n");
    for ((method, route, status), (_, s)) in &map {
        let _ = writeln!(
            out,
            "dashpose_http_request_seconds_sum{{method=\"{method}\",route=\"{route}\",status=\"{status}\"}} {s:.6}"
        );
    }
    Ok(([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], out).into_response())
}

/// The OpenAPI 3.1 document of this API.
pub async fn openapi_json() -> Response {
    (
        [(header::CONTENT_TYPE, "application/json")],
        super::openapi_json(),
    )
        .into_response()
}

/// Interactive docs, served by the binary itself: no CDN, no build-time download.
pub async fn docs() -> Html<&'static str> {
    Html(DOCS_HTML)
}

/// Fallback for unknown paths: the same JSON error shape as everything else.
pub async fn not_found() -> ApiError {
    ApiError::new(
        super::error::ErrorCode::NotFound,
        "no such endpoint; see /docs",
    )
}

/// Fallback for known paths with the wrong method.
pub async fn method_not_allowed() -> Response {
    let body = ErrorBody {
        code: super::error::ErrorCode::BadRequest,
        message: "method not allowed on this path; see /docs".into(),
    };
    (StatusCode::METHOD_NOT_ALLOWED, Json(body)).into_response()
}

/// A small renderer of `/openapi.json`: each operation with its parameters, body and responses,
/// and a form that sends it (multipart for `POST /clips`) and shows the answer.
const DOCS_HTML: &str = r#"<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>dashpose API</title>
<style>
body{font:14px/1.4 system-ui,sans-serif;margin:2em auto;max-width:60em;color:#222}
h1{margin-bottom:0}.op{border:1px solid #ccc;border-radius:6px;margin:1em 0;padding:.6em 1em}
.m{display:inline-block;min-width:4em;font-weight:bold;text-transform:uppercase}
.get{color:#06a}.post{color:#080}code,pre{background:#f5f5f5;padding:.1em .3em;border-radius:3px}
pre{padding:.6em;overflow:auto;max-height:25em}details summary{cursor:pointer}
input{margin:.2em}label{display:block}
</style></head><body>
<h1>dashpose API</h1><p id="info"></p><div id="ops">loading /openapi.json…</div>
<script>
const esc = s => String(s ?? "").replace(/[&<>"]/g, c => ({"&":"&amp;","<":"&lt;",">":"&gt;",'"':"&quot;"}[c]));
const ref = (spec, s) => s && s.$ref ? spec.components.schemas[s.$ref.split("/").pop()] : s;
function schemaText(spec, s, depth = 0) {
  s = ref(spec, s); if (!s || depth > 4) return "";
  if (s.properties) return "{" + Object.entries(s.properties).map(([k, v]) =>
    "\n" + "  ".repeat(depth + 1) + k + ": " + schemaText(spec, v, depth + 1)).join("") + "\n" + "  ".repeat(depth) + "}";
  if (s.items) return "[" + schemaText(spec, s.items, depth + 1) + "]";
  if (s.oneOf) return s.oneOf.map(x => schemaText(spec, x, depth)).join(" | ");
  return Array.isArray(s.type) ? s.type.join("|") : (s.type || "any");
}
async function send(form, method, path) {
  let url = path; const out = form.querySelector("pre.out"); const fd = new FormData();
  const query = new URLSearchParams(); let multipart = false;
  for (const el of form.querySelectorAll("input[data-in]")) {
    const where = el.dataset.in, name = el.name;
    if (where === "path") url = url.replace("{" + name + "}", encodeURIComponent(el.value));
    else if (where === "query" && el.value) query.set(name, el.value);
    else if (where === "form") { multipart = true;
      if (el.type === "file") { if (el.files[0]) fd.append(name, el.files[0]); }
      else if (el.value) fd.append(name, el.value); }
  }
  if ([...query].length) url += "?" + query;
  out.textContent = method.toUpperCase() + " " + url + " …";
  const res = await fetch(url, {method: method.toUpperCase(), body: multipart ? fd : undefined});
  const text = await res.text(); let shown = text;
  try { shown = JSON.stringify(JSON.parse(text), null, 2); } catch (_) {}
  out.textContent = res.status + " " + res.statusText + "\n" + shown;
}
fetch("/openapi.json").then(r => r.json()).then(spec => {
  document.getElementById("info").textContent = spec.info.title + " " + spec.info.version + " — OpenAPI " + spec.openapi;
  const ops = document.getElementById("ops"); ops.innerHTML = "";
  for (const [path, item] of Object.entries(spec.paths)) for (const [method, op] of Object.entries(item)) {
    const div = document.createElement("div"); div.className = "op";
    let inputs = (op.parameters || []).map(p => `<label>${esc(p.name)} (${esc(p.in)})
      <input data-in="${esc(p.in)}" name="${esc(p.name)}" placeholder="${esc(p.description)}"></label>`).join("");
    const body = op.requestBody && op.requestBody.content;
    if (body && body["multipart/form-data"]) {
      const s = ref(spec, body["multipart/form-data"].schema);
      for (const [k, v] of Object.entries(s.properties || {})) {
        const file = (ref(spec, v).format || ref(spec, v).contentMediaType) && k !== "metadata";
        inputs += `<label>${esc(k)} <input data-in="form" name="${esc(k)}" type="${file ? "file" : "text"}"></label>`;
      }
    }
    const responses = Object.entries(op.responses || {}).map(([code, r]) => {
      const c = r.content && Object.values(r.content)[0];
      return `<b>${esc(code)}</b> ${esc(r.description)}<pre>${esc(c ? schemaText(spec, c.schema) : "")}</pre>`;
    }).join("");
    const reqText = body ? Object.entries(body).map(([t, c]) => esc(t) + "<pre>" + esc(schemaText(spec, c.schema)) + "</pre>").join("") : "";
    div.innerHTML = `<span class="m ${method}">${method}</span> <code>${esc(path)}</code> ${esc(op.summary || "")}
      <details><summary>details and try it</summary><p>${esc(op.description || "")}</p>
      ${reqText ? "<h4>request body</h4>" + reqText : ""}<h4>responses</h4>${responses}
      <form>${inputs}<button type="submit">send</button><pre class="out"></pre></form></details>`;
    div.querySelector("form").addEventListener("submit", e => { e.preventDefault(); send(e.target, method, path); });
    ops.appendChild(div);
  }
}).catch(e => { document.getElementById("ops").textContent = "cannot load /openapi.json: " + e; });
</script></body></html>
"#;
