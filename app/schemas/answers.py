"""What ``POST /predict`` (and a stream, and the image model's ``answer``) answers, and an error's
body."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from app.depth.ray import Line
from app.schemas.requests import IN_FRAME, ImageSize, Vector3


class ObjectOut(BaseModel):
    index: int
    label: str | None
    centroid: tuple[float, float]
    box: tuple[float, float, float, float] | None
    score: float | None = Field(description="the detector's confidence; null for client objects")
    source: Literal["client", "detector"]
    position: Vector3 | None = Field(
        None, description=f"with camera: the object's centre, {IN_FRAME}; null: no reading"
    )
    position_source: Literal["client", "depth"] | None = None


class RankedObject(BaseModel):
    index: int
    label: str | None
    score: float = Field(description="the model's score for this object (ranks the objects)")
    probability: float = Field(
        ge=0,
        le=1,
        description="calibrated probability that the hand points at this object; over all "
        "objects and no_object_probability they sum to 1",
    )
    centroid: tuple[float, float]
    angle_deg: float | None = Field(
        None, description="with camera: degrees between the hand's ray and the object's centre"
    )


class RayOut(BaseModel):
    origin: Vector3 = Field(description=f"the fingertip, {IN_FRAME}")
    direction: Vector3 = Field(description="a unit vector")
    line: Line


class PlaceOut(BaseModel):
    point: Vector3 = Field(description=f"where the ray meets the table, {IN_FRAME}")
    distance_m: float = Field(description="from the ray's origin")
    across_m: float = Field(description="1 sigma of the place, across the ray's track")
    along_m: float = Field(description="1 sigma of the place, along it")


class HandSpace(BaseModel):
    landmarks: list[Vector3 | None] = Field(description=f"the 21 landmarks, {IN_FRAME}")
    sources: list[Literal["depth", "shape", "none"]] = Field(
        description="each landmark's: its own depth reading, the placed metric shape, or none"
    )
    placed_by: Literal["depth", "depth only", "pixels"] = Field(
        description="depth: the shape placed by the depth; depth only: no shape, the readings "
        "alone; pixels: no depth, the shape placed by its size (a tenth of the distance)"
    )
    ray: RayOut | None
    pointed_place: PlaceOut | None
    reason: str | None = Field(description="why there is no ray, or no pointed place")


class HandOut(BaseModel):
    index: int
    handedness: Literal["Left", "Right"] | None
    landmarks: list[tuple[float, float]]
    pointing: bool = Field(description="true when an object outranks the non-object token")
    target: RankedObject | None
    no_object_score: float
    no_object_probability: float = Field(
        ge=0, le=1, description="calibrated probability that the hand points at no object"
    )
    ranking: list[RankedObject]
    space: HandSpace | None = Field(None, description="with camera: the hand in metres")


class ModelInfo(BaseModel):
    name: str
    version: str


class Timings(BaseModel):
    decode: float = 0.0
    hands: float = 0.0
    objects: float = 0.0
    queue: float = 0.0
    inference: float = 0.0
    space: float = 0.0
    total: float = 0.0


class TableOut(BaseModel):
    normal: Vector3 = Field(description="unit, towards the camera's side (up)")
    point: Vector3 = Field(description="the middle of the readings fitted to, or the client's")
    source: Literal["fitted", "client"]
    inliers: int = Field(description="depth readings on it (0: the client's)")
    rms_m: float = Field(description="their distance from it, root mean square")


class SpaceOut(BaseModel):
    frame: Literal["camera", "robot"] = Field(
        description="what every 3D answer is in: the robot's base (camera.to_robot), else the "
        "camera's (x right, y down, z forward); metres"
    )
    depth: bool = Field(description="whether a depth frame came with the request")
    table: TableOut | None
    table_reason: str | None = Field(description="why there is no table")


class PredictResponse(BaseModel):
    image: ImageSize
    objects: list[ObjectOut]
    hands: list[HandOut]
    model: ModelInfo
    timings_ms: Timings
    space: SpaceOut | None = Field(None, description="with camera: the frame of the 3D answers")


class ErrorBody(BaseModel):
    code: str
    message: str
    request_id: str | None = Field(
        None, description="the request's X-Request-ID (sent, or made by the service)"
    )


class ErrorResponse(BaseModel):
    error: ErrorBody
