//! The warnings of a case's plan in the run the service shows: the paper's numerics
//! (`fidelity = "paper"`: h = H/128, Δt = 5e-4) are queued, and the Newtonian (De = 0) case,
//! above the particle-coupling accuracy bound, carries the warning at submit, on `GET`
//! and in the run list; a Giesekus case at the same numerics carries none.

use shearflow_protocol::{RunList, RunView};
use shearflow_server::{Config, Server};

fn paper_case(fluid: &str) -> String {
    format!(
        r#"{{"name":"paper","flow":{{"re":0.5}},"fluid":{fluid},
        "numerics":{{"fidelity":"paper"}},"run":{{"t_end":200.0,"sample_every":0.25}},
        "particles":[{{"a":0.16666666666666666,"b":0.041666666666666664,
        "position":[0.5,0.0,0.5],"orientation":[0.0,0.31,0.95],"motion":"fixed-center"}}]}}"#
    )
}

#[tokio::test]
async fn a_step_above_the_coupling_bound_is_queued_with_its_warning() {
    let data = tempfile::tempdir().unwrap();
    let config = Config::new(data.path().to_path_buf(), "127.0.0.1:0".parse().unwrap());
    let server = Server::build(config).await.unwrap();
    let url = server.url();
    let _task = tokio::spawn(async move {
        server.run_until(std::future::pending()).await.unwrap();
    });
    let http = reqwest::Client::new();
    let submit = |body: String| {
        http.post(format!("{url}/v1/runs"))
            .header("content-type", "application/json")
            .body(body)
            .send()
    };
    let r = submit(paper_case(r#"{"model":"newtonian"}"#))
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    let newtonian: RunView = r.json().await.unwrap();
    let [w] = &newtonian.warnings[..] else {
        panic!("one warning expected: {:?}", newtonian.warnings);
    };
    assert_eq!(w.pointer, "/numerics/dt");
    assert!(
        w.message.contains("nu_s dt/h^2 = 16.384")
            && w.message.contains("-31.1 % at nu_s dt/h^2 = 16.4"),
        "{}",
        w.message
    );
    let r = submit(paper_case(
        r#"{"model":"giesekus","de":2.0,"alpha":0.2,"eta_r":0.091}"#,
    ))
    .await
    .unwrap();
    assert_eq!(r.status(), 202);
    let giesekus: RunView = r.json().await.unwrap();
    assert!(giesekus.warnings.is_empty(), "{:?}", giesekus.warnings);

    let got: RunView = http
        .get(format!("{url}/v1/runs/{}", newtonian.id))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(got.warnings, newtonian.warnings);
    let list: RunList = http
        .get(format!("{url}/v1/runs"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let warned: Vec<_> = list.runs.iter().map(|r| (r.id, r.warnings.len())).collect();
    assert_eq!(warned, vec![(giesekus.id, 0), (newtonian.id, 1)]);
}
