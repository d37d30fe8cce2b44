# Generalization levels of the simulated benchmark (paper, Appendix "Evaluation Details").
# `base` is the training scene (L0). Each level lists only what it changes; everything else is `base`.
# L2 changes all three factors, each to a value that no L1 level uses.
# Frames: robot base, x forward (away from the robot), y left, z up, metres; fovy in degrees.

base:
  background: {texture: green_felt}            # the original green background
  camera:                                       # in front of the robot, facing it (D435: 42 deg vertical);
    position: [1.0, 0.015, 0.80]                #   its centre crop holds every object start and drop point
    lookat: [0.52, 0.015, 0.0]
    fovy: 42.0
  lighting: {direction: [-0.3, 0.2, -1.0], diffuse: 0.65, ambient: 0.35}
  objects:
    block: {shape: box, size: 0.045, rgba: [0.85, 0.16, 0.12, 1.0]}     # transport
    cup: {shape: cup, size: 0.07, rgba: [0.92, 0.92, 0.95, 1.0]}        # dumping
    ball: {shape: sphere, size: 0.018, rgba: [0.98, 0.80, 0.10, 1.0]}
    bowl: {shape: bowl, size: 0.16, rgba: [0.20, 0.35, 0.80, 1.0]}
    pad: {shape: box, size: 0.14, rgba: [0.72, 0.56, 0.38, 1.0]}       # cardboard target area

levels:
  L0: {}

  L1_bg:
    background: {texture: white_leather}

  L1_obj:                                       # transport: a ball of another size and colour;
    objects:                                    # dumping: another bowl and cardboard colour
      block: {shape: sphere, size: 0.06, rgba: [0.95, 0.95, 0.95, 1.0]}
      bowl: {size: 0.19, rgba: [0.85, 0.30, 0.55, 1.0]}
      pad: {rgba: [0.30, 0.30, 0.32, 1.0]}

  L1_cam:                                       # upper left, 16 cm away; D415: 40 deg vertical
    camera:
      position: [0.96, -0.135, 0.85]
      lookat: [0.52, -0.015, 0.0]
      fovy: 40.0

  L2:
    background: {texture: geometric_cloth}
    objects:
      block: {shape: cylinder, size: 0.05, rgba: [0.15, 0.55, 0.90, 1.0]}
      bowl: {size: 0.14, rgba: [0.95, 0.55, 0.10, 1.0]}
      pad: {rgba: [0.55, 0.75, 0.35, 1.0]}
    camera:                                     # lower right, 17 cm away, wider view
      position: [0.98, 0.165, 0.72]
      lookat: [0.53, 0.035, 0.0]
      fovy: 46.0
