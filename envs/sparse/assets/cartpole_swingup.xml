<!--
  Cart-pole for SparseCartpoleSwingup-v0, a MuJoCo rebuild of the box2d model of rllab
  (rllab/envs/box2d/models/cartpole.xml.mako, used by VIME's envs/cartpole_swingup_env_x.py).
  Physical parameters from that model: gravity 10 (pybox2d's default world), cart a box of
  4/sqrt(12) x 3/sqrt(12) at density 1 (mass 1 kg), pole 0.1 x 1.0 at density 1 (mass 0.1 kg,
  length 1 m, hinged at its lower end on the top of the cart), force on the cart limited to
  [-10, 10] N, control period 0.05 s (here 5 steps of 0.01 s). Friction in the box2d model is
  negligible (0.0005 and 2e-6) and is left out. The hinge turns about -y so that, as in box2d,
  a positive angle turns the pole counter-clockwise in the x-z plane (tip towards -x); angle 0 is
  upright, pi hanging down. The pole sits 0.26 m in front of the cart (y) only to be visible.
-->
<mujoco model="sparse_cartpole_swingup">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.01" gravity="0 0 -10" integrator="RK4"/>
  <default>
    <geom contype="0" conaffinity="0"/>
    <joint damping="0" armature="0"/>
  </default>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="1 1 1" rgb2="0.6 0.7 0.8" width="64" height="64"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.2 0.3 0.4" rgb2="0.3 0.4 0.5" width="64" height="64"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>
  </asset>
  <worldbody>
    <light pos="0 -4 6" dir="0 0.5 -1" directional="true"/>
    <geom name="floor" type="plane" pos="0 0 -0.1" size="6 3 0.1" material="grid"/>
    <geom name="track" type="box" pos="0 0 -0.05" size="3.5 0.05 0.05" rgba="0.4 0.4 0.4 1"/>
    <geom name="left_stop" type="box" pos="-3 0 0.1" size="0.02 0.1 0.2" rgba="0.8 0.2 0.2 1"/>
    <geom name="right_stop" type="box" pos="3 0 0.1" size="0.02 0.1 0.2" rgba="0.8 0.2 0.2 1"/>
    <body name="cart" pos="0 0 0.4330127">
      <joint name="slider" type="slide" axis="1 0 0"/>
      <inertial pos="0 0 0" mass="1" diaginertia="0.1 0.1 0.1"/>
      <geom name="cart" type="box" size="0.5773503 0.2 0.4330127" rgba="0.7 0.5 0.3 1"/>
      <body name="pole" pos="0 -0.26 0.4330127">
        <joint name="hinge" type="hinge" axis="0 -1 0"/>
        <!-- 0.1 kg plate 0.1 x 1.0: I_cm = m (w^2 + h^2) / 12 about the hinge axis. -->
        <inertial pos="0 0 0.5" mass="0.1" diaginertia="0.00841667 0.00841667 0.0000833"/>
        <geom name="pole" type="box" pos="0 0 0.5" size="0.05 0.05 0.5" rgba="0.3 0.6 0.9 1"/>
        <site name="tip" pos="0 0 1" size="0.04"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="force" joint="slider" gear="1" ctrllimited="true" ctrlrange="-10 10"/>
  </actuator>
</mujoco>
