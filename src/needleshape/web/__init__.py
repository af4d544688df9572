"""The browser view of a live session (static files served by needleshape.live.server)."""
