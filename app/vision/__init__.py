"""The image side: frames decoded and checked, MediaPipe's hands, the object detector, the
detections cached per scene, and the drawing of an answer on a frame."""
