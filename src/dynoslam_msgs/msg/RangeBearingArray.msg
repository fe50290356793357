# All detections of one sensor sweep; header.stamp is the measurement time, frame base_link.
std_msgs/Header header
RangeBearing[] detections
