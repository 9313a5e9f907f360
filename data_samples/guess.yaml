at:
- 0.5
- -0.8
heading: -90.0
preset: standing
