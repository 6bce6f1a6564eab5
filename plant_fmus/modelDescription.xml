<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="2.0"
  modelName="WMRPlant"
  guid="{7afb0e38-15c4-4c11-9564-3ef1593ae733}"
  description="Differential-drive wheeled mobile robot: kinematics, rigid-body dynamics, two DC motors (armature resistance, optional inductance, back-EMF, torque constant, gear), viscous + Coulomb friction with sticking at v = 0 and omega = 0 (stick-slip: |F| &lt;= f holds the speed at 0), disturbance. Fixed-step RK4 substeps of at most h_max that locate every reversal and breakaway inside the step. One robot per instance. Documentation: documentation/index.html."
  author="the wmr-cosim authors"
  version="1.1"
  copyright="Copyright (c) the wmr-cosim authors"
  license="MIT (documentation/licenses/license.txt)"
  generationTool="wmr-cosim plant_fmus (hand-written C)"
  variableNamingConvention="flat"
  numberOfEventIndicators="0">

  <CoSimulation
    modelIdentifier="WMRPlant"
    canHandleVariableCommunicationStepSize="true"
    canInterpolateInputs="false"
    maxOutputDerivativeOrder="0"
    canRunAsynchronuously="false"
    canBeInstantiatedOnlyOncePerProcess="false"
    canNotUseMemoryManagementFunctions="false"
    canGetAndSetFMUstate="true"
    canSerializeFMUstate="true"
    providesDirectionalDerivative="false">
    <SourceFiles>
      <File name="model.c"/>
      <File name="fmi2.c"/>
    </SourceFiles>
  </CoSimulation>

  <UnitDefinitions>
    <Unit name="s"><BaseUnit s="1"/></Unit>
    <Unit name="m"><BaseUnit m="1"/></Unit>
    <Unit name="rad"><BaseUnit rad="1"/></Unit>
    <Unit name="m/s"><BaseUnit m="1" s="-1"/></Unit>
    <Unit name="rad/s"><BaseUnit rad="1" s="-1"/></Unit>
    <Unit name="V"><BaseUnit kg="1" m="2" s="-3" A="-1"/></Unit>
    <Unit name="A"><BaseUnit A="1"/></Unit>
    <Unit name="kg"><BaseUnit kg="1"/></Unit>
    <Unit name="kg.m2"><BaseUnit kg="1" m="2"/></Unit>
    <Unit name="Ohm"><BaseUnit kg="1" m="2" s="-3" A="-2"/></Unit>
    <Unit name="H"><BaseUnit kg="1" m="2" s="-2" A="-2"/></Unit>
    <Unit name="V.s/rad"><BaseUnit kg="1" m="2" s="-2" A="-1" rad="-1"/></Unit>
    <Unit name="N.m/A"><BaseUnit kg="1" m="2" s="-2" A="-1"/></Unit>
    <Unit name="N.s/m"><BaseUnit kg="1" s="-1"/></Unit>
    <Unit name="N.m.s/rad"><BaseUnit kg="1" m="2" s="-1" rad="-1"/></Unit>
    <Unit name="N"><BaseUnit kg="1" m="1" s="-2"/></Unit>
    <Unit name="N.m"><BaseUnit kg="1" m="2" s="-2"/></Unit>
  </UnitDefinitions>

  <LogCategories>
    <Category name="logEvents" description="instantiation and mode changes (only with loggingOn)"/>
    <Category name="logStatusWarning" description="warnings (always reported)"/>
    <Category name="logStatusDiscard" description="status queries that are not available (fmi2GetStatus and the like; only with loggingOn)"/>
    <Category name="logStatusError" description="errors (always reported)"/>
  </LogCategories>

  <DefaultExperiment startTime="0" stopTime="10" stepSize="0.001"/>

  <ModelVariables>
    <!-- index 1 -->
    <ScalarVariable name="time" valueReference="0" causality="independent" variability="continuous" description="simulation time">
      <Real unit="s"/>
    </ScalarVariable>
    <!-- index 2 -->
    <ScalarVariable name="u_R" valueReference="1" causality="input" variability="continuous" description="right motor voltage">
      <Real unit="V" start="0"/>
    </ScalarVariable>
    <!-- index 3 -->
    <ScalarVariable name="u_L" valueReference="2" causality="input" variability="continuous" description="left motor voltage">
      <Real unit="V" start="0"/>
    </ScalarVariable>
    <!-- index 4 -->
    <ScalarVariable name="x" valueReference="3" causality="output" variability="continuous" initial="calculated" description="position x">
      <Real unit="m"/>
    </ScalarVariable>
    <!-- index 5 -->
    <ScalarVariable name="y" valueReference="4" causality="output" variability="continuous" initial="calculated" description="position y">
      <Real unit="m"/>
    </ScalarVariable>
    <!-- index 6 -->
    <ScalarVariable name="theta" valueReference="5" causality="output" variability="continuous" initial="calculated" description="heading (continuous, not wrapped)">
      <Real unit="rad"/>
    </ScalarVariable>
    <!-- index 7 -->
    <ScalarVariable name="v" valueReference="6" causality="output" variability="continuous" initial="calculated" description="forward speed">
      <Real unit="m/s"/>
    </ScalarVariable>
    <!-- index 8 -->
    <ScalarVariable name="omega" valueReference="7" causality="output" variability="continuous" initial="calculated" description="yaw rate">
      <Real unit="rad/s"/>
    </ScalarVariable>
    <!-- index 9 -->
    <ScalarVariable name="omega_R" valueReference="8" causality="output" variability="continuous" initial="calculated" description="right wheel speed (v + R omega)/r">
      <Real unit="rad/s"/>
    </ScalarVariable>
    <!-- index 10 -->
    <ScalarVariable name="omega_L" valueReference="9" causality="output" variability="continuous" initial="calculated" description="left wheel speed (v - R omega)/r">
      <Real unit="rad/s"/>
    </ScalarVariable>
    <!-- index 11 -->
    <ScalarVariable name="i_R" valueReference="10" causality="output" variability="continuous" initial="calculated" description="right armature current">
      <Real unit="A"/>
    </ScalarVariable>
    <!-- index 12 -->
    <ScalarVariable name="i_L" valueReference="11" causality="output" variability="continuous" initial="calculated" description="left armature current">
      <Real unit="A"/>
    </ScalarVariable>
    <!-- index 13 -->
    <ScalarVariable name="m" valueReference="12" causality="parameter" variability="fixed" initial="exact" description="mass, > 0">
      <Real min="0" unit="kg" start="9"/>
    </ScalarVariable>
    <!-- index 14 -->
    <ScalarVariable name="J" valueReference="13" causality="parameter" variability="fixed" initial="exact" description="yaw moment of inertia, > 0">
      <Real min="0" unit="kg.m2" start="5"/>
    </ScalarVariable>
    <!-- index 15 -->
    <ScalarVariable name="R" valueReference="14" causality="parameter" variability="fixed" initial="exact" description="half wheel track, > 0">
      <Real min="0" unit="m" start="0.2"/>
    </ScalarVariable>
    <!-- index 16 -->
    <ScalarVariable name="r" valueReference="15" causality="parameter" variability="fixed" initial="exact" description="wheel radius, > 0">
      <Real min="0" unit="m" start="0.05"/>
    </ScalarVariable>
    <!-- index 17 -->
    <ScalarVariable name="r_a" valueReference="16" causality="parameter" variability="fixed" initial="exact" description="armature resistance, > 0">
      <Real min="0" unit="Ohm" start="1.6"/>
    </ScalarVariable>
    <!-- index 18 -->
    <ScalarVariable name="L_a" valueReference="17" causality="parameter" variability="fixed" initial="exact" description="armature inductance, >= 0 (0: algebraic currents)">
      <Real min="0" unit="H" start="0"/>
    </ScalarVariable>
    <!-- index 19 -->
    <ScalarVariable name="k_b" valueReference="18" causality="parameter" variability="fixed" initial="exact" description="back-EMF constant, >= 0">
      <Real min="0" unit="V.s/rad" start="0.019"/>
    </ScalarVariable>
    <!-- index 20 -->
    <ScalarVariable name="k_tau" valueReference="19" causality="parameter" variability="fixed" initial="exact" description="torque constant, > 0">
      <Real min="0" unit="N.m/A" start="0.2639"/>
    </ScalarVariable>
    <!-- index 21 -->
    <ScalarVariable name="n_g" valueReference="20" causality="parameter" variability="fixed" initial="exact" description="gear ratio, > 0">
      <Real min="0" start="10"/>
    </ScalarVariable>
    <!-- index 22 -->
    <ScalarVariable name="b_v" valueReference="21" causality="parameter" variability="tunable" initial="exact" description="viscous friction, translation (30 k_u1, k_u1 = n_g k_tau/r_a = 1.649375), >= 0">
      <Real min="0" unit="N.s/m" start="49.48125"/>
    </ScalarVariable>
    <!-- index 23 -->
    <ScalarVariable name="b_w" valueReference="22" causality="parameter" variability="tunable" initial="exact" description="viscous friction, rotation (30 k_u1), >= 0">
      <Real min="0" unit="N.m.s/rad" start="49.48125"/>
    </ScalarVariable>
    <!-- index 24 -->
    <ScalarVariable name="f_v" valueReference="23" causality="parameter" variability="tunable" initial="exact" description="Coulomb friction, translation (4 k_u1), >= 0; at v = 0 the robot sticks while |F| &lt;= f_v, F = (tau_R + tau_L)/r - d_v sin t">
      <Real min="0" unit="N" start="6.5975"/>
    </ScalarVariable>
    <!-- index 25 -->
    <ScalarVariable name="f_w" valueReference="24" causality="parameter" variability="tunable" initial="exact" description="Coulomb friction, rotation (4 k_u1), >= 0; at omega = 0 the robot sticks while |M| &lt;= f_w, M = R (tau_R - tau_L)/r - d_w cos t">
      <Real min="0" unit="N.m" start="6.5975"/>
    </ScalarVariable>
    <!-- index 26 -->
    <ScalarVariable name="d_v" valueReference="25" causality="parameter" variability="tunable" initial="exact" description="disturbance force d_v sin(t)">
      <Real unit="N" start="0.1"/>
    </ScalarVariable>
    <!-- index 27 -->
    <ScalarVariable name="d_w" valueReference="26" causality="parameter" variability="tunable" initial="exact" description="disturbance torque d_w cos(t)">
      <Real unit="N.m" start="0.1"/>
    </ScalarVariable>
    <!-- index 28 -->
    <ScalarVariable name="u_max" valueReference="27" causality="parameter" variability="tunable" initial="exact" description="supply limit: inputs clipped to +-u_max when > 0 (0 = off)">
      <Real min="0" unit="V" start="0"/>
    </ScalarVariable>
    <!-- index 29 -->
    <ScalarVariable name="h_max" valueReference="28" causality="parameter" variability="fixed" initial="exact" description="largest internal RK4 substep, > 0 (reversals and breakaway are located inside a substep)">
      <Real min="0" unit="s" start="0.001"/>
    </ScalarVariable>
    <!-- index 30 -->
    <ScalarVariable name="x0" valueReference="29" causality="parameter" variability="fixed" initial="exact" description="initial x">
      <Real unit="m" start="0"/>
    </ScalarVariable>
    <!-- index 31 -->
    <ScalarVariable name="y0" valueReference="30" causality="parameter" variability="fixed" initial="exact" description="initial y">
      <Real unit="m" start="0"/>
    </ScalarVariable>
    <!-- index 32 -->
    <ScalarVariable name="theta0" valueReference="31" causality="parameter" variability="fixed" initial="exact" description="initial heading">
      <Real unit="rad" start="0"/>
    </ScalarVariable>
    <!-- index 33 -->
    <ScalarVariable name="v0" valueReference="32" causality="parameter" variability="fixed" initial="exact" description="initial forward speed">
      <Real unit="m/s" start="0"/>
    </ScalarVariable>
    <!-- index 34 -->
    <ScalarVariable name="omega0" valueReference="33" causality="parameter" variability="fixed" initial="exact" description="initial yaw rate">
      <Real unit="rad/s" start="0"/>
    </ScalarVariable>
  </ModelVariables>

  <ModelStructure>
    <Outputs>
      <Unknown index="4" dependencies=""/>
      <Unknown index="5" dependencies=""/>
      <Unknown index="6" dependencies=""/>
      <Unknown index="7" dependencies=""/>
      <Unknown index="8" dependencies=""/>
      <Unknown index="9" dependencies=""/>
      <Unknown index="10" dependencies=""/>
      <Unknown index="11" dependencies="2"/>
      <Unknown index="12" dependencies="3"/>
    </Outputs>
    <InitialUnknowns>
      <Unknown index="4" dependencies="30"/>
      <Unknown index="5" dependencies="31"/>
      <Unknown index="6" dependencies="32"/>
      <Unknown index="7" dependencies="33"/>
      <Unknown index="8" dependencies="34"/>
      <Unknown index="9" dependencies="15 16 33 34"/>
      <Unknown index="10" dependencies="15 16 33 34"/>
      <Unknown index="11" dependencies="2 15 16 17 18 19 21 28 33 34"/>
      <Unknown index="12" dependencies="3 15 16 17 18 19 21 28 33 34"/>
    </InitialUnknowns>
  </ModelStructure>

</fmiModelDescription>
