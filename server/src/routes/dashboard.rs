//! The dashboard: `GET /` (the page) and `GET /dashboard/{file}` (its script, style sheet
//! and icon), plain HTML, JavaScript and SVG compiled into the binary from
//! `server/dashboard/` (no build step; nothing is fetched from elsewhere). The page reads the
//! API like any client, with the token the user typed (kept in the browser's
//! sessionStorage), so it needs no route or permission of its own.
//!
//! Every file is served with a Content-Security-Policy that allows only this origin (no
//! inline script or style, no framing), `X-Content-Type-Options: nosniff` and
//! `Cache-Control: no-cache` (an updated binary serves its own files at once).

use axum::extract::Path;
use axum::extract::rejection::PathRejection;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use shearflow_protocol::ProblemDetails;

use crate::error::ApiError;

/// What the browser may load for these pages: only this origin's scripts, styles, images and
/// API; no plugins, no `<base>`, no form posts, no framing.
pub(crate) const CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self'; \
    img-src 'self'; connect-src 'self'; base-uri 'none'; form-action 'none'; \
    frame-ancestors 'none'";

const INDEX: &str = include_str!("../../dashboard/index.html");

/// The files under `/dashboard/`: name, content type, bytes.
const FILES: &[(&str, &str, &str)] = &[
    (
        "app.js",
        "text/javascript; charset=utf-8",
        include_str!("../../dashboard/app.js"),
    ),
    (
        "app.css",
        "text/css; charset=utf-8",
        include_str!("../../dashboard/app.css"),
    ),
    (
        "icon.svg",
        "image/svg+xml",
        include_str!("../../dashboard/icon.svg"),
    ),
];

fn serve(content_type: &'static str, body: &'static str) -> Response {
    let mut response = (StatusCode::OK, body).into_response();
    let h = response.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(CSP),
    );
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    response
}

/// The dashboard (an HTML page): the runs list with state, progress and ETA; a page per run
/// with its live p_z(t), |y_p|(t) and mean |p_i|, and cancel and resume buttons; the sweeps
/// list; and a page per sweep with its counts by state, its members, cancel, resume and
/// retry-failed, and the regime plot (the time-averaged mean |p_z| against De, one line per
/// other parameter's value). It reads the API with the token typed into it when the server
/// needs one.
#[utoipa::path(
    get,
    path = "/",
    tag = "dashboard",
    responses(
        (status = 200, description = "The dashboard page", content_type = "text/html", body = String,
            headers(("Content-Security-Policy" = String, description = "Only this origin"))),
    ),
)]
pub(crate) async fn index() -> Response {
    serve("text/html; charset=utf-8", INDEX)
}

/// A file of the dashboard: `app.js`, `app.css` or `icon.svg`.
#[utoipa::path(
    get,
    path = "/dashboard/{file}",
    tag = "dashboard",
    params(("file" = String, Path, description = "File name")),
    responses(
        (status = 200, description = "The file",
            content(("text/javascript"), ("text/css"), ("image/svg+xml"))),
        (status = 404, description = "No such file", body = ProblemDetails, content_type = "application/problem+json"),
    ),
)]
pub(crate) async fn file(path: Result<Path<String>, PathRejection>) -> Result<Response, ApiError> {
    let Path(name) = path.map_err(crate::routes::runs::path_error)?;
    FILES
        .iter()
        .find(|(n, _, _)| *n == name)
        .map(|(_, content_type, body)| serve(content_type, body))
        .ok_or_else(|| ApiError::NotFound(format!("the dashboard has no file {name:?}")))
}

#[cfg(test)]
mod tests {
    use super::{FILES, INDEX};

    /// Every file the page names is served, and the page loads nothing from elsewhere and
    /// has no inline script or style (the CSP would block them).
    #[test]
    fn the_page_names_only_served_files() {
        for (attr, end) in [("src=\"", '"'), ("href=\"", '"')] {
            for part in INDEX.split(attr).skip(1) {
                let target = &part[..part.find(end).unwrap()];
                if target.starts_with('#') {
                    continue;
                }
                if target == "/v1/runs" {
                    continue;
                }
                let name = target
                    .strip_prefix("/dashboard/")
                    .unwrap_or_else(|| panic!("{target} is not a dashboard file"));
                assert!(
                    FILES.iter().any(|(n, _, _)| *n == name),
                    "{name} is not served"
                );
            }
        }
        assert!(!INDEX.contains("style="), "inline style");
        assert!(!INDEX.contains("<style"), "inline style");
        for script in INDEX.split("<script").skip(1) {
            assert!(
                script.starts_with(" src="),
                "inline script: <script{script}"
            );
        }
    }
}
