"""UnDeepVO: monocular visual odometry with absolute scale, learned from unlabeled stereo video.

Conventions used everywhere in this package (stated once, here):

* Camera frame: x right, y down, z forward (KITTI / OpenCV). Units: metres and pixels.
* Pixel coordinates: ``(u, v)`` with the centre of the top-left pixel at ``(0, 0)``.
* A transform named ``T_a_b`` maps points expressed in frame ``b`` into frame ``a``:
  ``p_a = T_a_b @ p_b``. It is a ``(4, 4)`` homogeneous matrix (or ``(B, 4, 4)``).
  KITTI pose files hold ``T_w_cam(k)``: the pose of the left camera at frame ``k`` in the
  coordinates of frame 0.
* The pose network, given frames ``(k, k+1)``, predicts ``T_k_k1``: the pose of the camera at
  ``k+1`` in the frame of camera ``k``. Chaining gives ``T_w_k1 = T_w_k @ T_k_k1``.
* Depth is metric z-depth along the optical axis, ``(B, 1, H, W)``; 0 means "no value".
"""

__version__ = "0.1.0"
