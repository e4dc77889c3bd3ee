"""The bend-angle estimators: their latest estimates, and the ultrasound overlay frames."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Response

from backend.api.deps import RuntimeDep, latest_snapshot

router = APIRouter(tags=["estimators"])


# what a row says of the tip beside the angle; None where the estimator gives no tip
TIP_FIELDS = ("tip_mm", "direction", "plane_mm", "tip_age_s")


@router.get("/api/estimators")
async def estimators(runtime: RuntimeDep) -> dict[str, Any]:
    """Every bend-angle estimator with its latest estimate (angle, age, quality, rejections),
    and which one closes the loop. Beside the angle, the tip it came from: ``tip_mm`` and the
    unit ``direction`` of a tracker that gives a pose (MR tracking coils: scanner frame, mm,
    seed 003 Fig. 11), ``plane_mm`` (lateral, depth) of ultrasound's needle centre in its image
    plane, and ``tip_age_s``; each None where the estimator has none (EM, fused)."""
    snap = latest_snapshot(runtime)
    rows = [{**dict.fromkeys(TIP_FIELDS), **row} for row in snap.get("angles") or []]
    return {"feedback": snap["controller"]["feedback"], "estimators": rows}


@router.get(
    "/api/estimators/{name}/overlay.jpg",
    response_class=Response,
    responses={
        200: {"content": {"image/jpeg": {}}, "description": "the newest annotated frame"},
        404: {"description": "no such ultrasound estimator, or no frame yet"},
    },
)
async def overlay(name: str, runtime: RuntimeDep) -> Response:
    """The ultrasound estimator's newest frame with its region of interest and the detected
    tip drawn on it (JPEG, refreshed about 5 times a second)."""
    rows = latest_snapshot(runtime).get("angles") or []
    kinds = {r["name"]: r["kind"] for r in rows}
    if kinds.get(name) != "ultrasound_angle":
        us = [n for n, k in kinds.items() if k == "ultrasound_angle"]
        raise HTTPException(
            404,
            f"no ultrasound estimator named {name!r} (ultrasound estimators: {', '.join(us) or 'none'})",
        )
    got = runtime.mirror.overlay(name)
    if got is None:
        raise HTTPException(404, f"{name} has not produced a frame yet")
    age_s, jpeg = got
    return Response(
        jpeg,
        media_type="image/jpeg",
        headers={"Cache-Control": "no-store", "X-Frame-Age-S": f"{age_s:.3f}"},
    )
