"""Making a CPG model: the training sets recorded from the IK gait, the paper's inductive learning
(phases (a) to (c)), the command's phase (d), and the model file. What runs a trained model is in
hexbot.gaits (the network cpg.py, the frozen step cpg_command.py, the file and its gait
cpg_model.py), which imports nothing from here: the robot needs torch and a model file, not this
package.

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
    (d) command  with a command grid: the body's rhythm kept, a readout polynomial in the command
               fitted by least squares (steering).

Each of (a) to (c) trains a batch of random initializations at once (one forward pass) with
RMSprop and keeps the best, judged by a free run from the initial state (evaluation).

The modules, in the order a run uses them:

    ik_dataset the IK gait at its default command, recorded as the paper prepared its recordings
               (`hexbot record-ik`)
    ik_grid    the IK gait over a grid of commands and along a walk through them, phase (d)'s
               training set (`hexbot record-ik --grid`)
    evaluation the target as one period, the common phase shift, free runs and their figures
    settings   what a run is asked to do (PhaseConfig, SteeringConfig, TrainConfig) and the targets
               its result is held to (TARGETS)
    reports    what a run tells: the progress line, each phase's report and the whole run's
    loop       the training loop: RMSprop on windows of a run, through a hand-written backward pass
    selection  judging a batch by its free run: the period measured, the frequency calibrated,
               the member kept
    phases     phases (a) to (c), and what the merge into a body needs
    steering   phase (d): the command pathway, its least-squares readout, its judgement
    pipeline   `train`: the phases one after the other, and `check_targets`
    export     the trained body as a hexbot CPG file, with a fingerprint of its output

The commands are in hexbot/cli/train.py.
"""
