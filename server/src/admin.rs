//! Admin endpoints, under [`ADMIN_PREFIX`](crate::http_security::ADMIN_PREFIX): operator
//! actions on the fused state. They need the admin bearer token ([`crate::http_security`])
//! and reach the core only through the fusion task's command channel
//! ([`crate::ingest::AdminCommand`]), so the core keeps a single writer.
//!
//! | route | effect |
//! |---|---|
//! | `POST /api/v1/admin/robots/{id}/forget` | drops the robot's landmarks, tiles, alignment and trajectory of its current epoch ([`ServerCore::forget_robot`](crate::core::ServerCore::forget_robot)); its further messages of that epoch are ignored, its next epoch is accepted |

use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Serialize;

use crate::core::Forgotten;
use crate::http::{AppState, ErrorView, error_response, unknown_robot};
use crate::ingest::AdminCommand;

/// The body of `POST /api/v1/admin/robots/{id}/forget`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, utoipa::ToSchema)]
pub struct ForgetView {
    /// The robot.
    pub robot: String,
    /// What was dropped.
    pub forgotten: Forgotten,
}

#[utoipa::path(post, path = "/api/v1/admin/robots/{id}/forget", tag = "admin",
    summary = "Forget a robot's current map (landmarks, tiles, alignment, trajectory) until its agent restarts",
    description = "Needs the admin bearer token. The robot's further messages of the same epoch are ignored; \
                   a new epoch (a restarted agent) is accepted. When this answers, the served map no longer has its contributions.",
    params(("id" = String, Path, description = "Robot id")),
    security(("bearer" = [])),
    responses(
        (status = 200, description = "What was dropped", body = ForgetView),
        (status = 400, description = "Not a robot id", body = ErrorView),
        (status = 401, description = "No bearer token, or not a valid one (`WWW-Authenticate: Bearer`)", body = ErrorView),
        (status = 403, description = "The read token, or no admin token configured", body = ErrorView),
        (status = 404, description = "Unknown robot", body = ErrorView),
        (status = 503, description = "The fusion task is not running or has commands queued", body = ErrorView),
    ))]
pub(crate) async fn forget_robot(State(state): State<AppState>, Path(id): Path<String>) -> Response {
    if !fleetmap_proto::keys::valid_robot_id(&id) {
        return unknown_robot(&id);
    }
    let Some(admin) = &state.admin else {
        return error_response(StatusCode::SERVICE_UNAVAILABLE, "no fusion task is running");
    };
    let (reply, forgotten) = tokio::sync::oneshot::channel();
    if admin.try_send(AdminCommand::ForgetRobot { robot: id.clone(), reply }).is_err() {
        return error_response(StatusCode::SERVICE_UNAVAILABLE, "the fusion task has commands queued; retry");
    }
    match forgotten.await {
        Ok(Some(forgotten)) => {
            (StatusCode::OK, axum::Json(ForgetView { robot: id, forgotten })).into_response()
        }
        Ok(None) => unknown_robot(&id),
        Err(_) => error_response(StatusCode::SERVICE_UNAVAILABLE, "the fusion task stopped"),
    }
}
