//! Criterion benchmark of one 0.1 s chassis step (ten 10 ms substeps, four wheels).

use criterion::{criterion_group, criterion_main, Criterion};
use dynadreamer_core::sim::chassis::Chassis;
use dynadreamer_core::sim::fleet::{self, VehicleInstance};
use dynadreamer_core::sim::maneuver::RandomDriver;
use std::hint::black_box;

fn chassis_step(c: &mut Criterion) {
    for name in ["Model3", "Microlino", "Fusorosa"] {
        let vehicle = VehicleInstance::nominal(&fleet::vehicle(name).unwrap());
        let mut chassis = Chassis::new(vehicle, 0.0, 0.0, 0.0, 10.0);
        let mut driver = RandomDriver::new(1);
        let actions: Vec<_> = (0..1024).map(|_| driver.next_action()).collect();
        let mut k = 0;
        c.bench_function(&format!("chassis_step/{name}"), |b| {
            b.iter(|| {
                k = (k + 1) % actions.len();
                black_box(chassis.step(black_box(actions[k])))
            })
        });
    }
}

criterion_group!(benches, chassis_step);
criterion_main!(benches);
