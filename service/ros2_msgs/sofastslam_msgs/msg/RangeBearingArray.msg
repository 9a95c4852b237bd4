# Range-bearing landmark detections of one sensor epoch, for the sofastslam service.
# See docs/ros2.md of the sofastslam repository.
#
# Detection i is (ranges[i], bearings[i]); ids and covariances are optional per message:
# either empty or one entry (ids) / four entries (covariances) per detection.

# An id for a detection whose landmark is not known (the filter associates it).
int64 UNKNOWN_ID = -1

# stamp: when the sensor saw the landmarks; frame_id: the sensor frame (base_link by default).
std_msgs/Header header

# Distance to each landmark [m], >= 0.
float64[] ranges

# Bearing of each landmark [rad], counter-clockwise from the frame's x axis, in [-2 pi, 2 pi].
float64[] bearings

# Landmark id of each detection (>= 0), or UNKNOWN_ID; empty: every id unknown.
int64[] ids

# Row-major 2x2 covariance of (range [m], bearing [rad]) of each detection, 4 values per
# detection; empty: the run's sensor model. The service's filter uses the run's sensor model.
float64[] covariances
