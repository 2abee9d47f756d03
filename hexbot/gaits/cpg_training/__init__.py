"""Training the CPG network on the IK gait: the paper's inductive learning, phases (a) to (c).

    (a) unit   one Matsuoka unit learns 0.5 + 0.5 sin(t/2), the gait frequency in model units; its
               Ta, Tr, w_fe, beta become the shared unit parameters of every later network.
    (b) legs   a 3-unit leg network (coxa, femur, tibia) learns the joint signals of all six legs,
               one readout per leg, starting from (a)'s unit parameters: the six legs of the
               body are copies of it, so they share its period exactly (see phases.train_legs).
    (c) body   six copies are merged into one 18-unit network, coupled coxa to coxa only, with an
               initial coupling the fixed-point condition allows (`max_coupling`), the same on
               every coxa, the block-diagonal W_out refitted by least squares, then everything is
               trained, with the frequency regularizer off (coupling biases the frequency
               estimate), and the readout refitted once more.

Each phase trains a batch of random initializations at once (one forward pass) with RMSprop and
keeps the best, judged by a free run from the initial state (hexbot.gaits.cpg_eval).

The modules, in the order a run uses them:

    settings   what a run is asked to do (PhaseConfig, TrainConfig) and the targets its result is
               held to (TARGETS)
    reports    what a run tells: the progress line, each phase's report and the whole run's
    loop       the training loop: RMSprop on windows of a run, through a hand-written backward pass
    selection  judging a batch by its free run: the period measured, the frequency calibrated,
               the member kept
    phases     the three phases, and what the merge into a body needs
    pipeline   `train`: the three phases one after the other, and `check_targets`
    export     the trained body as a hexbot CPG file, with a fingerprint of its output

The command, `hexbot train`, is in hexbot/cli/train.py.

The network is hexbot.gaits.cpg, the judgement of a free run hexbot.gaits.cpg_eval, the file
format and the gait that runs it hexbot.gaits.cpg_model: running a trained model needs nothing
from this package, which only makes models.
"""
