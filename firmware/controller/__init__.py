"""The motion controller: twist in, wheel setpoints out, odometry from driver feedback."""
