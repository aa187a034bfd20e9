"""OpenCV's own sparse-flow and corner functions, captured when cvdeeppt is first imported.

cvdeeppt calls these, never ``cv2.<name>`` looked up at run time, so that its plug-in
(``install(replace=True)``) can point ``cv2.calcOpticalFlowPyrLK`` at Deep-PT without Deep-PT's own
Lucas-Kanade refinement calling itself.
"""
import cv2

__all__ = ["calcOpticalFlowPyrLK", "goodFeaturesToTrack"]

calcOpticalFlowPyrLK = cv2.calcOpticalFlowPyrLK
goodFeaturesToTrack = cv2.goodFeaturesToTrack
