name: mode
bandwidth_deg: 45.0   # geodesic angle that makes a mode
