<!--
The double link of the swing-up task (pireps_torch.tasks.SwingUpTask, num_links=2) as MJCF:
two hinges about +y, q = 0 both links up (+z), q1 = π hanging down; uniform 1 m, 1 kg rods
(inertia m l²/12 about the centre of mass, set explicitly so no geometry adds mass); viscous
friction 0.025 N·m·s as joint damping; torques clipped to ±10 N·m by ctrlrange; no contacts.
MuJoCo's Euler integrator is semi-implicit (q̇ += h q̈, then q += h q̇) and, with eulerdamp
disabled, treats the damping explicitly as SwingUpTask does: the same discrete map as its
default integrator, with timestep dt/10 = 0.0066 s and frame_skip 10 (docs/robots.md).
-->
<mujoco model="double_link">
  <option timestep="0.0066" integrator="Euler" gravity="0 0 -9.81">
    <flag eulerdamp="disable" contact="disable"/>
  </option>
  <worldbody>
    <body name="link0" pos="0 0 0">
      <joint name="joint0" type="hinge" axis="0 1 0" damping="0.025"/>
      <inertial pos="0 0 0.5" mass="1" diaginertia="0.08333333333333333 0.08333333333333333 1e-9"/>
      <geom type="capsule" fromto="0 0 0 0 0 1" size="0.04" mass="0" contype="0" conaffinity="0"/>
      <body name="link1" pos="0 0 1">
        <joint name="joint1" type="hinge" axis="0 1 0" damping="0.025"/>
        <inertial pos="0 0 0.5" mass="1" diaginertia="0.08333333333333333 0.08333333333333333 1e-9"/>
        <geom type="capsule" fromto="0 0 0 0 0 1" size="0.04" mass="0" contype="0" conaffinity="0"/>
        <site name="tip" pos="0 0 1"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="joint0" joint="joint0" gear="1" ctrllimited="true" ctrlrange="-10 10"/>
    <motor name="joint1" joint="joint1" gear="1" ctrllimited="true" ctrlrange="-10 10"/>
  </actuator>
</mujoco>
