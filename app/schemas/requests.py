"""What a client sends: ``POST /predict``'s bodies and parameters, the objects and the camera
every transport reads the same way, and the number types they are made of."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, model_validator

from app.depth.ray import DEFAULT_LINE, Line
from app.inference.engine import ModelName


def _a_number(value: Any) -> Any:
    """A JSON number, not a boolean or a string that reads as one (pydantic's lax mode would
    take ``true`` as 1 and ``"480"`` as 480); a whole float (``640.0``) stays a valid int."""
    if isinstance(value, bool | str):
        raise ValueError("must be a number")
    return value


# coordinates: finite numbers, integers taken (strict: no booleans, no strings)
Finite = Annotated[float, Field(allow_inf_nan=False, strict=True)]
Whole = Annotated[int, BeforeValidator(_a_number)]  # a count or a size
Point = tuple[Finite, Finite]
Box = tuple[Finite, Finite, Finite, Finite]
Point3 = tuple[Finite, Finite, Finite]
Vector3 = tuple[float, float, float]
IN_FRAME = "metres, in the answer's frame (the robot's with camera.to_robot, else the camera's)"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class ImageSize(_Strict):
    width: Whole = Field(gt=0, le=100_000)
    height: Whole = Field(gt=0, le=100_000)


class HandIn(_Strict):
    landmarks: list[Point] = Field(description="21 MediaPipe landmarks (x, y) in pixels")
    handedness: Literal["Left", "Right"] | None = Field(
        None, description="the person's own hand, as they would name it"
    )
    world_landmarks: list[Point3] | None = Field(
        None,
        description="with camera: MediaPipe's 21 world landmarks, the hand's metric shape "
        "(metres, origin at the hand's centre, x right and y down on the image), as its hand "
        "landmarker gives them; they place the hand in 3D where depth is missing",
    )


class ObjectIn(_Strict):
    label: str | None = Field(None, max_length=200)
    centroid: Point | None = None
    box: Box | None = Field(None, description="[x0, y0, x1, y1] in pixels; its centre is used")
    position: Point3 | None = Field(
        None,
        description=f"with camera: the object's centre, {IN_FRAME}; alone, its pixel is its "
        "projection",
    )

    @model_validator(mode="after")
    def _one_location(self) -> ObjectIn:
        if self.centroid is not None and self.box is not None:
            raise ValueError("give an object a centroid or a box, not both")
        if self.centroid is None and self.box is None and self.position is None:
            raise ValueError("give an object a centroid, a box or a position")
        if self.box is not None and (self.box[2] < self.box[0] or self.box[3] < self.box[1]):
            raise ValueError("a box must satisfy x1 >= x0 and y1 >= y0")
        return self


class TableIn(_Strict):
    """The table top as a plane, where the client knows it (else it is fitted to the depth)."""

    normal: Point3 = Field(description="its normal, either way up")
    point: Point3 = Field(description=f"a point on it, {IN_FRAME}")


class CameraIn(_Strict):
    """The colour camera the frame (or the landmarks) come from, for answers in metres
    (``docs/depth.md``): pinhole intrinsics in pixels of the colour frame, to which a depth
    frame must be aligned pixel for pixel."""

    fx: Finite = Field(description="focal length, pixels")
    fy: Finite = Field(description="focal length, pixels")
    cx: Finite = Field(description="principal point, pixels; inside the frame")
    cy: Finite = Field(description="principal point, pixels; inside the frame")
    distortion: list[Finite] | None = Field(
        None, description="Brown–Conrady k1, k2, p1, p2[, k3] (OpenCV's order; none: undistorted)"
    )
    to_robot: list[list[Finite]] | None = Field(
        None,
        description="the rigid 4 x 4 transform (rows) from the camera's frame (x right, y down, "
        "z forward) to the robot's base: with it, every 3D input and answer is in the robot's "
        "frame",
    )
    depth_scale: Finite = Field(
        0.001, gt=0, le=1, description="metres a unit of a depth PNG (millimetres: 0.001)"
    )
    table: TableIn | None = None
    line: Line = Field(DEFAULT_LINE, description="the finger line the ray runs along")


class PredictRequest(_Strict):
    image: ImageSize
    hands: list[HandIn]
    objects: list[ObjectIn]
    camera: CameraIn | None = Field(
        None, description="for answers in metres (docs/depth.md): each hand's ray and place"
    )
    top_k: Whole | None = Field(None, ge=1, description="ranking length (all objects when absent)")
    model: ModelName | None = Field(
        None,
        description="the model to answer with (GET /info lists those served; default: its "
        "default_model)",
    )


MAX_QUERIES, MAX_QUERY_CHARS = 32, 64
# one query: 1 to MAX_QUERY_CHARS characters, no comma, no space or tab at either end; between
# queries a comma with spaces or tabs around it. What this matches is exactly what the route's
# split-and-strip accepts, so the document and the service agree on every string.
_QUERY = f"[^, \\t](?:[^,]{{0,{MAX_QUERY_CHARS - 2}}}[^, \\t])?"
QUERIES_PATTERN = f"^[ \\t]*{_QUERY}(?:[ \\t]*,[ \\t]*{_QUERY}){{0,{MAX_QUERIES - 1}}}[ \\t]*$"


class PredictParams(BaseModel):
    """The query parameters of ``POST /predict`` (``app/http/predict.py`` parses them from the
    query string with this model and documents them in the OpenAPI spec from it)."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    model: ModelName | None = Field(None, description="overrides the body's model")
    top_k: int | None = Field(None, ge=1, description="for image bodies")
    queries: str | None = Field(
        None,
        max_length=2000,
        pattern=QUERIES_PATTERN,
        description=f"for images without objects: what the detector looks for, comma-separated "
        f"(default: the configured list): at most {MAX_QUERIES} queries of 1 to "
        f"{MAX_QUERY_CHARS} characters each, spaces and tabs around them ignored",
    )
    annotate: bool = Field(
        False,
        description="for images: answer with the frame as a JPEG with the answer drawn on it "
        "(also when the request accepts image/jpeg and not JSON); header X-MMITF-Hands holds "
        "each hand's pointing and target",
    )
    scene: str | None = Field(
        None,
        min_length=1,
        max_length=128,
        description="for images without objects: a scene id whose detections are reused "
        "(detected on its first frame, refreshed in the background when stale or changed)",
    )
