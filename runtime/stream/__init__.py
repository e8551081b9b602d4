"""A camera stream: tracking between relocalizations, its motion model and guided matching, and replay
(a recorded sequence through the localizer, frame by frame) with the outputs its poses go to."""
