"""Live shape estimation: FBG sources (replay, sm130), sinks (UDP, OpenIGTLink) (``gtkit live``)."""
