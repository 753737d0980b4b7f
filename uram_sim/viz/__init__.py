"""Pictures: city previews now; episode video and Rerun recordings later."""
