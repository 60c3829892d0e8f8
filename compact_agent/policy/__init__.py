"""The network as a policy: torchrl actor/critic modules (`actor`), gymnasium steppers (`stepper`, `streaming`),
checkpoints (`saving`) and which envs a checkpoint runs on (`scenarios`)."""
