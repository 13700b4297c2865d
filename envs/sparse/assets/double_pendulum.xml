<!--
  Double pendulum for SparseDoublePendulum-v0, a MuJoCo rebuild of the box2d model of rllab
  (rllab/envs/box2d/models/double_pendulum.xml.mako, used by rllab's double_pendulum_env.py and
  VIME's envs/double_pendulum_env_x.py). Physical parameters from that model: gravity 10
  (pybox2d's default world), two links of 1 m x 0.1 m at density 5 (0.5 kg each), hinged end to
  end under a fixed pivot at the origin, simulation step 0.01 s with frame_skip 2, torque limit
  [-50, 50] N m. The motor sits on the base joint (pivot to link 1), the only actuated joint in
  thesis 5.3.1.2's description; rllab's model puts it on the joint between the links, which
  the environment can select with actuated_joint="elbow". Hinges turn about -y so that, as in
  box2d, a positive angle turns a link counter-clockwise in the x-z plane; angle 0 hangs down.
-->
<mujoco model="sparse_double_pendulum">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.01" gravity="0 0 -10" integrator="RK4"/>
  <default>
    <geom contype="0" conaffinity="0"/>
    <joint type="hinge" axis="0 -1 0" damping="0" armature="0"/>
  </default>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="1 1 1" rgb2="0.6 0.7 0.8" width="64" height="64"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.2 0.3 0.4" rgb2="0.3 0.4 0.5" width="64" height="64"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>
  </asset>
  <worldbody>
    <light pos="0 -4 6" dir="0 0.5 -1" directional="true"/>
    <geom name="floor" type="plane" pos="0 0 -2.5" size="4 3 0.1" material="grid"/>
    <geom name="pivot" type="cylinder" fromto="0 0.1 0 0 -0.1 0" size="0.06" rgba="0.4 0.4 0.4 1"/>
    <site name="target" pos="0 0 2" size="0.06" rgba="0.2 0.8 0.2 0.6"/>
    <body name="link1" pos="0 0 0">
      <joint name="base"/>
      <!-- 0.5 kg plate 0.1 x 1.0: I_cm = m (w^2 + h^2) / 12 about the hinge axis. -->
      <inertial pos="0 0 -0.5" mass="0.5" diaginertia="0.04208333 0.04208333 0.00041667"/>
      <geom name="link1" type="box" pos="0 0 -0.5" size="0.05 0.05 0.5" rgba="0.7 0.5 0.3 1"/>
      <body name="link2" pos="0 0 -1">
        <joint name="elbow"/>
        <inertial pos="0 0 -0.5" mass="0.5" diaginertia="0.04208333 0.04208333 0.00041667"/>
        <geom name="link2" type="box" pos="0 0 -0.5" size="0.05 0.05 0.5" rgba="0.3 0.6 0.9 1"/>
        <site name="tip" pos="0 0 -1" size="0.05"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="torque" joint="base" gear="1" ctrllimited="true" ctrlrange="-50 50"/>
  </actuator>
</mujoco>
