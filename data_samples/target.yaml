kind: chessboard
inner_corners:
- 9
- 6
square: 0.12
margin: 0.12
