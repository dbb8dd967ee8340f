//! `CalibrateLoopClosure` over localhost: the fit the server answers is
//! `alc_core::calibration::calibrate` on the same attempts, bit for bit,
//! and its `parameters` plan as they are; bad attempts and priors get
//! INVALID_ARGUMENT naming the field, too many attempts or members
//! RESOURCE_EXHAUSTED before any work; a recalibration in a planning
//! request changes `P_LC` exactly as `Recalibration::apply` says; the
//! candidates' `members` are the attempts a robot logs; and calibrations
//! count in the metrics under their own method.

use alc_test_support as support;

use alc::api::{AlcService, Limits};
use alc::proto::{self, active_loop_closure_server::ActiveLoopClosure};
use alc::server::ServerConfig;
use alc_core::Cancel;
use alc_core::calibration::{Attempt, CalibrationModel, Prior, attempt_probability};
use alc_core::probability::{LoopClosureModel, RecalibratedModel, Recalibration, TanhExpModel, cluster_probability};
use prost::Message;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use support::TestServer;
use tonic::Code;

/// The prior the server uses when the request sets none: the planner's
/// defaults, `log_sd` 1.
fn default_prior() -> Prior {
    let d = alc_core::PlannerParams::default();
    Prior { view_score_gain: d.view_score_gain, length_scale: d.loop_closure_length_scale, log_sd: 1.0 }
}

/// `n` attempts of 1 to 5 members each (view scores uniform in [0, 1],
/// `l_-` uniform in [0, 40] m) whose outcome is drawn from the paper's
/// family at `c_v`, `c_l` (Eq. 9 with Sec. V-B's model:
/// `P = 1 − Π(1 − tanh(c_v s_i) · exp(−l_i² / c_l²))`), recalibrated by
/// `truth`.
fn draw(n: usize, cv: f64, cl: f64, truth: Recalibration, seed: u64) -> Vec<proto::LoopClosureAttempt> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let members: Vec<(f64, f64)> = (0..rng.random_range(1..=5)).map(|_| (rng.random::<f64>(), 40.0 * rng.random::<f64>())).collect();
            let p = truth.apply(attempt_probability(&members, cv, cl).0);
            let closed = rng.random::<f64>() < p;
            proto::LoopClosureAttempt { members: members.into_iter().map(|(view_score, l_minus)| proto::AttemptMember { view_score, l_minus }).collect(), closed }
        })
        .collect()
}

/// The same attempts as the core takes them.
fn core_attempts(attempts: &[proto::LoopClosureAttempt]) -> Vec<Attempt> {
    attempts.iter().map(|a| Attempt { members: a.members.iter().map(|m| (m.view_score, m.l_minus)).collect(), closed: a.closed }).collect()
}

fn request(attempts: Vec<proto::LoopClosureAttempt>) -> proto::CalibrateLoopClosureRequest {
    proto::CalibrateLoopClosureRequest { attempts, ..Default::default() }
}

/// `base`'s planning request with the calibrated parameters in it.
fn with_parameters(mut base: proto::ComputeTargetRequest, p: &proto::PlannerParameters) -> proto::ComputeTargetRequest {
    let params = base.parameters.get_or_insert_with(Default::default);
    params.view_score_gain = p.view_score_gain;
    params.loop_closure_length_scale = p.loop_closure_length_scale;
    params.loop_closure_recalibration = p.loop_closure_recalibration;
    base
}

fn err<T>(r: Result<tonic::Response<T>, tonic::Status>) -> tonic::Status {
    match r {
        Ok(_) => panic!("expected the call to be refused, it was answered"),
        Err(s) => s,
    }
}

/// INVALID_ARGUMENT whose message starts with `message` and whose
/// `BadRequest` names `field`.
fn invalid(status: &tonic::Status, field: &str, message: &str) {
    use tonic_types::StatusExt;
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(status.message().starts_with(message), "expected {message:?}, got {:?}", status.message());
    let details = status.get_error_details();
    let violation = &details.bad_request().expect("BadRequest details").field_violations[0];
    assert_eq!(violation.field, field, "{status:?}");
}

/// Data from the paper's family and data it cannot fit (its log-odds
/// halved and shifted): the server answers with exactly what the core's
/// `calibrate` gives on the same attempts, the fit lands near the truth,
/// the chosen model is the one the data call for, and the answer's
/// `parameters` go into a planning request as they are.
#[tokio::test]
async fn a_fit_over_localhost_is_the_core_fit_bit_for_bit_and_its_parameters_plan() {
    let server = TestServer::start().await;
    let mut client = server.client().await;
    let cases = [
        ("the paper's family", draw(600, 0.8, 12.0, Recalibration::IDENTITY, 11), CalibrationModel::Paper),
        ("a recalibrated family", draw(600, 0.8, 12.0, Recalibration { intercept: 1.0, slope: 0.5 }, 3), CalibrationModel::Recalibrated),
    ];
    for (name, attempts, model) in cases {
        let direct = alc_core::calibration::calibrate(&core_attempts(&attempts), &default_prior(), &Cancel::new()).unwrap();
        let got = client.calibrate_loop_closure(request(attempts)).await.unwrap_or_else(|s| panic!("{name}: {s:?}")).into_inner();
        assert_eq!(got, alc::api::calibrate::response(&direct), "{name}");
        let p = got.parameters.as_ref().expect("parameters");
        // Bit for bit, and the proto fields carry the core's numbers.
        assert_eq!(p.view_score_gain.map(f64::to_bits), Some(direct.fit.view_score_gain.to_bits()), "{name}");
        assert_eq!(p.loop_closure_length_scale.map(f64::to_bits), Some(direct.fit.length_scale.to_bits()), "{name}");
        assert_eq!(got.view_score_gain_log_standard_error.to_bits(), direct.fit.log_standard_errors[0].to_bits());
        assert_eq!(got.paper.as_ref().unwrap().log_likelihood.to_bits(), direct.fit.log_likelihood.to_bits());
        assert_eq!(direct.model, model, "{name}: {:?}", direct.cross_validation);
        let expected_model = match model {
            CalibrationModel::Paper => proto::CalibrationModel::Paper,
            CalibrationModel::Recalibrated => proto::CalibrationModel::Recalibrated,
        };
        assert_eq!(got.model, expected_model as i32, "{name}");
        assert_eq!(p.loop_closure_recalibration.is_some(), model == CalibrationModel::Recalibrated, "{name}");
        if let Some(r) = p.loop_closure_recalibration {
            assert_eq!((r.intercept, r.slope), (direct.recalibrated.recalibration.intercept, direct.recalibrated.recalibration.slope));
        }
        // Every other planner parameter stays unset.
        let only = proto::PlannerParameters {
            view_score_gain: p.view_score_gain,
            loop_closure_length_scale: p.loop_closure_length_scale,
            loop_closure_recalibration: p.loop_closure_recalibration,
            ..Default::default()
        };
        assert_eq!(p, &only, "{name}");
        let cv = got.cross_validation.expect("600 attempts are cross-validated");
        assert_eq!(cv.folds, 5);
        assert!(got.paper.as_ref().unwrap().converged && got.recalibrated.as_ref().unwrap().converged, "{name}: {got:?}");
        let bins = &got.paper.as_ref().unwrap().reliability;
        assert_eq!((bins.len(), bins.iter().map(|b| b.attempts).sum::<u32>()), (10, 600), "{name}");
        if model == CalibrationModel::Paper {
            // From the family itself: near the truth (one draw; 600 attempts).
            let (fit_v, fit_l) = (p.view_score_gain.unwrap(), p.loop_closure_length_scale.unwrap());
            assert!((fit_v / 0.8 - 1.0).abs() < 0.2 && (fit_l / 12.0 - 1.0).abs() < 0.2, "{name}: c_v {fit_v}, c_l {fit_l}");
        }

        // The parameters plan, as they are, in both planning calls.
        let planning = with_parameters(alc_scenarios::fig1_loop(), p);
        let response = client.compute_target(planning.clone()).await.unwrap_or_else(|s| panic!("{name}: {s:?}")).into_inner();
        let t = support::target(&response);
        assert_eq!(t.status, proto::CandidateStatus::Evaluated as i32, "{name}");
        client.should_trigger(planning.should_trigger_request(30.0)).await.unwrap_or_else(|s| panic!("{name}: {s:?}"));
    }
    server.stop().await;
}

/// The prior's fields as the request sets them: the fit is the core's
/// with that prior; no attempts at all give the prior's centre.
#[tokio::test]
async fn the_prior_is_the_requests_and_no_attempts_give_its_centre() {
    let server = TestServer::start().await;
    let mut client = server.client().await;
    let attempts = draw(40, 1.5, 20.0, Recalibration::IDENTITY, 5);
    let prior = Prior { view_score_gain: 1.2, length_scale: 15.0, log_sd: 0.3 };
    let r = proto::CalibrateLoopClosureRequest {
        attempts: attempts.clone(),
        prior_view_score_gain: Some(prior.view_score_gain),
        prior_loop_closure_length_scale: Some(prior.length_scale),
        prior_log_sd: Some(prior.log_sd),
    };
    let got = client.calibrate_loop_closure(r).await.unwrap().into_inner();
    let direct = alc_core::calibration::calibrate(&core_attempts(&attempts), &prior, &Cancel::new()).unwrap();
    assert_eq!(got, alc::api::calibrate::response(&direct));

    let none = proto::CalibrateLoopClosureRequest { prior_view_score_gain: Some(1.2), prior_loop_closure_length_scale: Some(15.0), ..Default::default() };
    let got = client.calibrate_loop_closure(none).await.unwrap().into_inner();
    let p = got.parameters.unwrap();
    assert!((p.view_score_gain.unwrap() - 1.2).abs() < 1e-12 && (p.loop_closure_length_scale.unwrap() - 15.0).abs() < 1e-12, "{p:?}");
    assert_eq!((got.model, got.cross_validation), (proto::CalibrationModel::Paper as i32, None));
    server.stop().await;
}

type Mutation = Box<dyn Fn(&mut proto::CalibrateLoopClosureRequest)>;

fn member(r: &mut proto::CalibrateLoopClosureRequest, k: usize, i: usize) -> &mut proto::AttemptMember {
    &mut r.attempts[k].members[i]
}

/// Every malformed attempt and prior: INVALID_ARGUMENT with the field path
/// in the message and in the `BadRequest` details, and the server keeps
/// serving.
#[tokio::test]
async fn bad_attempts_and_priors_are_invalid_argument_naming_the_field() {
    let cases: Vec<(&str, &str, Mutation)> = vec![
        ("attempts[3].members", "attempts[3].members: must hold at least one member", Box::new(|r| r.attempts[3].members.clear())),
        ("attempts[1].members[0].view_score", "attempts[1].members[0].view_score: must be in [0, 1], got 1.5", Box::new(|r| member(r, 1, 0).view_score = 1.5)),
        ("attempts[2].members[1].view_score", "attempts[2].members[1].view_score: must be in [0, 1], got -0.1", Box::new(|r| member(r, 2, 1).view_score = -0.1)),
        ("attempts[0].members[0].view_score", "attempts[0].members[0].view_score: must be in [0, 1], got NaN", Box::new(|r| member(r, 0, 0).view_score = f64::NAN)),
        ("attempts[4].members[1].l_minus", "attempts[4].members[1].l_minus: must be in [0, 1e15] metres, got -1", Box::new(|r| member(r, 4, 1).l_minus = -1.0)),
        ("attempts[4].members[0].l_minus", "attempts[4].members[0].l_minus: must be in [0, 1e15] metres, got inf", Box::new(|r| member(r, 4, 0).l_minus = f64::INFINITY)),
        ("attempts[2].members[0].l_minus", "attempts[2].members[0].l_minus: must be in [0, 1e15] metres, got NaN", Box::new(|r| member(r, 2, 0).l_minus = f64::NAN)),
        ("prior_log_sd", "prior_log_sd: must be in [0.01, 10], got 0.001", Box::new(|r| r.prior_log_sd = Some(0.001))),
        ("prior_log_sd", "prior_log_sd: must be in [0.01, 10], got 10.5", Box::new(|r| r.prior_log_sd = Some(10.5))),
        ("prior_log_sd", "prior_log_sd: must be a finite number, got NaN", Box::new(|r| r.prior_log_sd = Some(f64::NAN))),
        ("prior_view_score_gain", "prior_view_score_gain: must be in (0, 1000000], got 0", Box::new(|r| r.prior_view_score_gain = Some(0.0))),
        ("prior_view_score_gain", "prior_view_score_gain: must be in (0, 1000000], got -2", Box::new(|r| r.prior_view_score_gain = Some(-2.0))),
        ("prior_loop_closure_length_scale", "prior_loop_closure_length_scale: must be in (0, 1e15], got 0", Box::new(|r| r.prior_loop_closure_length_scale = Some(0.0))),
        ("prior_loop_closure_length_scale", "prior_loop_closure_length_scale: must be a finite number, got inf", Box::new(|r| r.prior_loop_closure_length_scale = Some(f64::INFINITY))),
    ];
    let server = TestServer::start().await;
    let mut client = server.client().await;
    // Five attempts of two members each.
    let base = request((0..5).map(|k| proto::LoopClosureAttempt { members: vec![proto::AttemptMember { view_score: 0.5, l_minus: 3.0 }; 2], closed: k % 2 == 0 }).collect());
    client.calibrate_loop_closure(base.clone()).await.expect("the base request is valid");
    for (field, message, mutate) in &cases {
        let mut r = base.clone();
        mutate(&mut r);
        invalid(&err(client.calibrate_loop_closure(r).await), field, message);
    }
    // The edges of the ranges are valid.
    let mut edges = base.clone();
    (member(&mut edges, 0, 0).view_score, member(&mut edges, 0, 1).view_score, member(&mut edges, 1, 0).l_minus) = (0.0, 1.0, 0.0);
    (edges.prior_log_sd, edges.prior_view_score_gain) = (Some(0.01), Some(1e6));
    client.calibrate_loop_closure(edges).await.expect("the ends of the ranges");
    client.calibrate_loop_closure(proto::CalibrateLoopClosureRequest { prior_log_sd: Some(10.0), ..base }).await.expect("log_sd 10");
    server.stop().await;
}

/// A recalibration in `PlannerParameters` is validated as the proto says,
/// and the message and the details name its path from the request root.
#[tokio::test]
async fn a_bad_recalibration_in_planner_parameters_names_its_path() {
    let server = TestServer::start().await;
    let mut client = server.client().await;
    let cases = [
        ((0.0, 0.0), "parameters.loop_closure_recalibration.slope", "must be in (0, 100], got 0"),
        ((0.0, -0.5), "parameters.loop_closure_recalibration.slope", "must be in (0, 100], got -0.5"),
        ((0.0, 101.0), "parameters.loop_closure_recalibration.slope", "must be in (0, 100], got 101"),
        ((0.0, f64::NAN), "parameters.loop_closure_recalibration.slope", "must be a finite number, got NaN"),
        ((1e3, 1.0), "parameters.loop_closure_recalibration.intercept", "must be in [-100, 100] (log-odds), got 1000"),
        ((f64::NEG_INFINITY, 1.0), "parameters.loop_closure_recalibration.intercept", "must be a finite number, got -inf"),
    ];
    for ((intercept, slope), field, problem) in cases {
        let mut r = alc_scenarios::fig1_loop();
        r.parameters = Some(proto::PlannerParameters { loop_closure_recalibration: Some(proto::LoopClosureRecalibration { intercept, slope }), ..Default::default() });
        let message = format!("{field}: {problem}");
        invalid(&err(client.compute_target(r.clone()).await), field, &message);
        invalid(&err(client.should_trigger(r.should_trigger_request(10.0)).await), field, &message);
    }
    // The ends of the ranges plan.
    for (intercept, slope) in [(-100.0, 100.0), (100.0, 1e-300)] {
        let mut r = alc_scenarios::fig1_loop();
        r.parameters = Some(proto::PlannerParameters { loop_closure_recalibration: Some(proto::LoopClosureRecalibration { intercept, slope }), ..Default::default() });
        client.compute_target(r).await.unwrap_or_else(|s| panic!("({intercept}, {slope}): {s:?}"));
    }
    server.stop().await;
}

/// Over either limit the call is RESOURCE_EXHAUSTED naming the field and
/// the flag, with the words the service's own check uses, before any
/// work: before validation (the attempts are invalid too) and before
/// decoding (undecodable bytes follow them). At the limits it is answered.
#[tokio::test]
async fn too_many_attempts_or_members_are_refused_before_any_work() {
    let limits = Limits { max_attempts: 10, max_attempt_members: 25, ..Limits::default() };
    let server = TestServer::start_with(ServerConfig { limits, ..Default::default() }).await;
    let mut client = server.client().await;
    let in_process = AlcService::new(limits);
    let attempt = |n: usize| proto::LoopClosureAttempt { members: vec![proto::AttemptMember { view_score: 0.5, l_minus: 1.0 }; n], closed: true };
    // 10 attempts, 25 members: exactly at both limits.
    let at = request([vec![attempt(3); 5], vec![attempt(2); 5]].concat());
    client.calibrate_loop_closure(at.clone()).await.expect("at the limits");

    let mut attempts = at.clone();
    attempts.attempts.push(attempt(0));
    let mut members = at.clone();
    members.attempts[9].members.push(proto::AttemptMember { view_score: f64::NAN, l_minus: -1.0 });
    for (r, field, flag) in [(attempts, "attempts: 11 attempts", "--max-attempts"), (members, "attempts: 26 members in all", "--max-attempt-members")] {
        let status = err(client.calibrate_loop_closure(r.clone()).await);
        assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
        assert!(status.message().starts_with(field) && status.message().contains(flag), "{}", status.message());
        let own = err(in_process.calibrate_loop_closure(tonic::Request::new(r.clone())).await);
        assert_eq!((own.code(), own.message()), (status.code(), status.message()), "the wire scan and the service word it differently");
        // Before decoding: the same refusal with bytes prost cannot decode after them.
        let mut bytes = r.encode_to_vec();
        bytes.extend(support::GARBAGE);
        let status = calibrate_raw(server.channel().await, &bytes).await.expect_err("over a limit");
        assert_eq!((status.code(), status.message()), (own.code(), own.message()));
    }
    // Within the limits, undecodable bytes keep tonic's INTERNAL.
    let mut bytes = at.encode_to_vec();
    bytes.extend(support::GARBAGE);
    let status = calibrate_raw(server.channel().await, &bytes).await.expect_err("undecodable");
    assert_eq!(status.code(), Code::Internal, "{status:?}");
    client.calibrate_loop_closure(at).await.expect("still serving");
    server.stop().await;
}

/// Calls `CalibrateLoopClosure` with `body` as the request message's bytes.
async fn calibrate_raw(channel: tonic::transport::Channel, body: &[u8]) -> Result<Vec<u8>, tonic::Status> {
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready().await.map_err(|e| tonic::Status::unavailable(e.to_string()))?;
    let path = http::uri::PathAndQuery::from_static("/alc.v1.ActiveLoopClosure/CalibrateLoopClosure");
    grpc.unary(tonic::Request::new(body.to_vec()), path, support::RawCodec).await.map(tonic::Response::into_inner)
}

/// Eq. 9 of `members` (view score, `l_-`) under `model`, as the planner
/// computes it for a candidate at zero further travel.
fn p_lc(model: &dyn LoopClosureModel, members: &[proto::AttemptMember]) -> f64 {
    cluster_probability(model, members.iter().map(|m| (m.view_score, m.l_minus)), 0.0)
}

fn evaluated(c: &proto::Candidate) -> bool {
    c.status == proto::CandidateStatus::Evaluated as i32
}

/// With a recalibration in the parameters, every evaluated candidate's
/// `loop_closure_probability` is `Recalibration::apply` of Eq. 9 on its
/// members, bit for bit, and of the unrecalibrated answer's where both
/// evaluated the candidate at the same `l_M`; the target is still the
/// candidate of the largest reward, which branch and bound finds as the
/// exhaustive search does.
#[tokio::test]
async fn a_recalibration_changes_p_lc_exactly_as_apply_says() {
    let server = TestServer::start().await;
    let client = server.client().await;
    let r = Recalibration { intercept: 0.7, slope: 0.6 };
    let defaults = alc_core::PlannerParams::default();
    let paper = TanhExpModel { view_score_gain: defaults.view_score_gain, length_scale: defaults.loop_closure_length_scale };
    let recalibrated = RecalibratedModel { model: paper, recalibration: r };
    let plan = |strategy: proto::SelectionStrategy, recalibration: Option<Recalibration>| {
        let mut request = alc_scenarios::fig1_loop();
        request.parameters = Some(proto::PlannerParameters {
            strategy: strategy.into(),
            loop_closure_recalibration: recalibration.map(|r| proto::LoopClosureRecalibration { intercept: r.intercept, slope: r.slope }),
            ..Default::default()
        });
        let mut client = client.clone();
        async move { client.compute_target(request).await.unwrap().into_inner() }
    };
    let plain = plan(proto::SelectionStrategy::Exhaustive, None).await;
    let exhaustive = plan(proto::SelectionStrategy::Exhaustive, Some(r)).await;
    let mut changed = 0;
    let mut compared = 0;
    for (c, before) in exhaustive.candidates.iter().zip(&plain.candidates) {
        assert_eq!(c.index, before.index);
        if !evaluated(c) {
            continue;
        }
        let p = c.loop_closure_probability.unwrap();
        assert_eq!(p.to_bits(), p_lc(&recalibrated, &c.members).to_bits(), "candidate {}", c.index);
        assert_eq!(p.to_bits(), r.apply(p_lc(&paper, &c.members)).to_bits(), "candidate {}", c.index);
        if evaluated(before) && before.map_distance == c.map_distance {
            let q = before.loop_closure_probability.unwrap();
            assert_eq!(p.to_bits(), r.apply(q).to_bits(), "candidate {}: {q} recalibrated", c.index);
            compared += 1;
            changed += usize::from(p != q);
        }
        assert!(c.reward.unwrap() <= c.reward_upper_bound, "candidate {}: R > R_ub", c.index);
    }
    assert!(compared > 0 && changed > 0, "{compared} compared, {changed} changed");
    // The target is the largest reward, and branch and bound agrees.
    let t = support::target(&exhaustive);
    assert!(evaluated(t));
    for c in exhaustive.candidates.iter().filter(|c| evaluated(c)) {
        assert!(c.reward.unwrap() <= t.reward.unwrap(), "candidate {} beats the target", c.index);
    }
    let bnb = plan(proto::SelectionStrategy::BranchAndBound, Some(r)).await;
    let b = support::target(&bnb);
    assert_eq!((b.index, b.reward), (t.index, t.reward));
    for c in &bnb.candidates {
        if c.status == proto::CandidateStatus::Pruned as i32 {
            assert!(c.reward_upper_bound <= b.reward.unwrap(), "candidate {} pruned above the target's reward", c.index);
        }
    }
    server.stop().await;
}

/// `Candidate.members` is parallel to `member_keyframe_ids` (each member's
/// view score is its keyframe's, and `l_- ≥ l_M`), also when the ids are
/// capped by `--max-member-ids`; only evaluated candidates carry it; and
/// a target's members sent back as an attempt are a valid calibration.
#[tokio::test]
async fn candidate_members_are_parallel_to_their_ids_and_make_attempts() {
    let capped = Limits { max_member_ids: 3, ..Limits::default() };
    for limits in [Limits::default(), capped] {
        let server = TestServer::start_with(ServerConfig { limits, ..Default::default() }).await;
        let mut client = server.client().await;
        let mut planning = alc_scenarios::fig1_loop();
        planning.parameters = Some(proto::PlannerParameters { strategy: proto::SelectionStrategy::Exhaustive.into(), ..Default::default() });
        let score: std::collections::HashMap<u64, f64> = planning.graph.as_ref().unwrap().keyframes.iter().map(|k| (k.id, k.view_score)).collect();
        let response = client.compute_target(planning).await.unwrap().into_inner();
        let mut attempts = Vec::new();
        let mut truncated = 0;
        for c in &response.candidates {
            if !evaluated(c) {
                assert!(c.members.is_empty(), "candidate {} is not evaluated but carries members", c.index);
                continue;
            }
            assert_eq!(c.members.len(), c.member_keyframe_ids.len(), "candidate {}", c.index);
            assert!(c.member_keyframe_ids.len() <= limits.max_member_ids && c.member_keyframe_ids.len() <= c.member_count as usize);
            truncated += usize::from((c.member_keyframe_ids.len() as u32) < c.member_count);
            let l_m = c.map_distance.unwrap();
            for (id, m) in c.member_keyframe_ids.iter().zip(&c.members) {
                assert_eq!(m.view_score, score[id], "candidate {}, keyframe {id}", c.index);
                assert!(m.l_minus >= l_m && m.l_minus.is_finite(), "candidate {}, keyframe {id}: l_- {} < l_M {l_m}", c.index, m.l_minus);
            }
            if c.member_count as usize == c.members.len() {
                // All members listed: Eq. 9 on them is the reported P_LC.
                let defaults = alc_core::PlannerParams::default();
                let model = TanhExpModel { view_score_gain: defaults.view_score_gain, length_scale: defaults.loop_closure_length_scale };
                assert_eq!(c.loop_closure_probability.unwrap().to_bits(), p_lc(&model, &c.members).to_bits(), "candidate {}", c.index);
            }
            attempts.push(proto::LoopClosureAttempt { members: c.members.clone(), closed: c.index % 2 == 0 });
        }
        let t = support::target(&response);
        assert!(!t.members.is_empty() && t.members.len() == t.member_keyframe_ids.len());
        if limits.max_member_ids == 3 {
            assert!(truncated > 0, "no cluster has more than 3 members");
        }
        // The robot's log: the targets' members and whether a loop closed.
        let n = attempts.len();
        assert!(n >= 2, "{n} evaluated candidates");
        let got = client.calibrate_loop_closure(request(attempts)).await.expect("members make attempts").into_inner();
        assert_eq!(got.paper.unwrap().reliability.iter().map(|b| b.attempts as usize).sum::<usize>(), n);
        server.stop().await;
    }
}

/// Calibrations count in the metrics under their own method, refused ones
/// included, with their queue and decode times.
#[tokio::test]
async fn calibrations_count_in_the_metrics_under_their_method() {
    let limits = Limits { max_attempts: 3, ..Limits::default() };
    let server = TestServer::start_with(ServerConfig { limits, ..Default::default() }).await;
    let mut client = server.client().await;
    let attempts = draw(3, 0.8, 12.0, Recalibration::IDENTITY, 1);
    client.calibrate_loop_closure(request(attempts.clone())).await.expect("calibrated");
    let mut bad = request(attempts.clone());
    bad.prior_log_sd = Some(0.0);
    client.calibrate_loop_closure(bad).await.expect_err("invalid");
    client.calibrate_loop_closure(request([attempts.clone(), attempts].concat())).await.expect_err("over --max-attempts");
    let lines = [
        r#"alc_requests_total{method="CalibrateLoopClosure",code="OK"} 1"#,
        r#"alc_requests_total{method="CalibrateLoopClosure",code="INVALID_ARGUMENT"} 1"#,
        r#"alc_requests_total{method="CalibrateLoopClosure",code="RESOURCE_EXHAUSTED"} 1"#,
        r#"alc_request_duration_seconds_count{method="CalibrateLoopClosure"} 3"#,
        r#"alc_request_queue_seconds_count{method="CalibrateLoopClosure"} 3"#,
        r#"alc_request_decode_seconds_count{method="CalibrateLoopClosure"} 2"#,
    ];
    // Each call counts once its answer's status has been sent.
    support::eventually(5.0, || lines.iter().all(|l| server.metrics.render().contains(l))).await;
    let text = server.metrics.render();
    for line in lines {
        assert!(text.contains(line), "missing {line:?} in\n{text}");
    }
    server.stop().await;
}
