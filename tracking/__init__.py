"""Images in, 3D positions out: stereo geometry, 2D point trackers and the 3D tracker."""
