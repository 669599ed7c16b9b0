//! Refuses what a web page could make a browser send: unsafe requests (anything but `GET`,
//! `HEAD`, `OPTIONS`, `TRACE`) with a foreign `Origin` (cross-site requests: a form or a
//! `fetch` with `Content-Type: text/plain` needs no preflight), and `Host` headers that name
//! another server (DNS rebinding: a name the attacker controls, resolved to 127.0.0.1).
//!
//! The server's own origins are `http://` + the bound address, `localhost`, `127.0.0.1` and
//! `[::1]` with the bound port. `Host` is checked on a loopback bind (the open mode, where a
//! request without a token is the admin `local`) and wherever extra hosts are configured; a
//! server bound beyond loopback without them needs tokens for everything and accepts any
//! `Host`. `Config::allowed_hosts` and `Config::allowed_origins` add to the accepted sets
//! (`*`: anything). A request without `Host` (HTTP/1.0) or without `Origin` (not a browser)
//! passes this check.

use std::collections::HashSet;
use std::net::SocketAddr;

use axum::extract::{Request, State};
use axum::http::{HeaderMap, Method, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use shearflow_protocol::FieldProblem;

use crate::error::ApiError;
use crate::{AppState, Config};

/// The accepted `Host` values and origins, lowercase.
#[derive(Debug)]
pub(crate) struct Guard {
    /// `None`: any `Host`.
    hosts: Option<HashSet<String>>,
    /// `None`: any origin.
    origins: Option<HashSet<String>>,
}

impl Guard {
    /// The sets of a server bound to `local` (the real port) with `config`'s additions.
    pub(crate) fn new(local: SocketAddr, config: &Config) -> Self {
        let port = local.port();
        let mut own: Vec<String> = [
            local.to_string(),
            format!("localhost:{port}"),
            format!("127.0.0.1:{port}"),
            format!("[::1]:{port}"),
        ]
        .into();
        if port == 80 {
            // A Host without a port names port 80.
            own.extend(["localhost", "127.0.0.1", "[::1]"].map(String::from));
        }
        let mut extra_hosts = Vec::new();
        for host in &config.allowed_hosts {
            let host = host.trim().to_ascii_lowercase();
            // `name` alone: that name with or without the bound port.
            if !has_port(&host) {
                extra_hosts.push(format!("{host}:{port}"));
            }
            extra_hosts.push(host);
        }
        let any = |list: &[String]| list.iter().any(|s| s.trim() == "*");
        let check_hosts = local.ip().is_loopback() || !config.allowed_hosts.is_empty();
        let hosts = (check_hosts && !any(&config.allowed_hosts))
            .then(|| own.iter().chain(&extra_hosts).cloned().collect());
        let origins = (!any(&config.allowed_origins)).then(|| {
            own.iter()
                .chain(&extra_hosts)
                .map(|h| format!("http://{h}"))
                .chain(
                    config
                        .allowed_origins
                        .iter()
                        .map(|o| o.trim().trim_end_matches('/').to_ascii_lowercase()),
                )
                .collect()
        });
        Self { hosts, origins }
    }

    /// Every problem of a request's `Host` and `Origin`.
    fn problems(&self, method: &Method, headers: &HeaderMap) -> Vec<FieldProblem> {
        let mut problems = Vec::new();
        if let (Some(hosts), Some(host)) = (&self.hosts, headers.get(header::HOST)) {
            let text = host.to_str().unwrap_or("").trim().to_ascii_lowercase();
            if !hosts.contains(&text) {
                problems.push(FieldProblem {
                    pointer: "/headers/host".into(),
                    message: format!(
                        "Host {host:?} names another server (allow it with --allowed-host)"
                    ),
                });
            }
        }
        let safe = matches!(
            *method,
            Method::GET | Method::HEAD | Method::OPTIONS | Method::TRACE
        );
        if let (false, Some(origins), Some(origin)) =
            (safe, &self.origins, headers.get(header::ORIGIN))
        {
            let text = origin.to_str().unwrap_or("").trim().to_ascii_lowercase();
            if !origins.contains(&text) {
                problems.push(FieldProblem {
                    pointer: "/headers/origin".into(),
                    message: format!(
                        "a {method} from origin {origin:?} is a cross-site request (allow it \
                         with --allowed-origin)"
                    ),
                });
            }
        }
        problems
    }
}

/// Whether `host` ends with a port (`name:1`, `[::1]:1`; not `[::1]`).
fn has_port(host: &str) -> bool {
    match host.rsplit_once(':') {
        Some((name, port)) => {
            !port.is_empty()
                && port.bytes().all(|b| b.is_ascii_digit())
                && (!name.starts_with('[') || name.ends_with(']'))
        }
        None => false,
    }
}

/// Middleware: 403 with every problem of the request's `Host` and `Origin`, before anything
/// else looks at it.
pub(crate) async fn check(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let problems = state.guard.problems(req.method(), req.headers());
    if problems.is_empty() {
        next.run(req).await
    } else {
        ApiError::CrossSite(problems).into_response()
    }
}

#[cfg(test)]
mod tests {
    use super::has_port;

    #[test]
    fn ports() {
        assert!(has_port("lab.example:8640"));
        assert!(has_port("[::1]:80"));
        assert!(!has_port("lab.example"));
        assert!(!has_port("[::1]"));
        assert!(!has_port("lab.example:"));
    }
}
