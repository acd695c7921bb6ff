//! The BatchNorm-MLP head against a PyTorch module with the same weights: loss, every
//! gradient, BatchNorm's running statistics, and the eval-mode mean.

use mcr::policy::{Head, HeadDims};
use mcr::weights::read_f32_safetensors;
use tch::{Device, Tensor};

use super::common::{head_fixtures, rel_diff, tensor};

#[test]
fn nll_gradients_and_batchnorm_statistics_match_pytorch() {
    let dims = HeadDims { feature_dim: 2048, proprio_dim: 16, hidden_dim: 1024, action_dim: 7 };
    let head = Head::load(&head_fixtures().join("head.safetensors"), dims, Device::Cpu)
        .expect("PyTorch's head file loads");
    let case = read_f32_safetensors(&head_fixtures().join("case.safetensors")).expect("case file");
    let input = tensor(&case["input"]);
    let actions = tensor(&case["actions"]);

    let loss = head.nll(&input, &actions, true).expect("valid shapes");
    let want = f64::from(case["loss"].data[0]);
    let got = loss.double_value(&[]);
    println!("NLL: mcr {got:.6}, PyTorch {want:.6}");
    assert!((got - want).abs() <= 1e-5 * want.abs().max(1.0), "loss {got} vs {want}");

    loss.backward();
    let vars = head.var_store().variables();
    for name in [
        "bn.weight",
        "bn.bias",
        "fc1.weight",
        "fc1.bias",
        "fc2.weight",
        "fc2.bias",
        "fc3.weight",
        "fc3.bias",
        "log_std",
    ] {
        let d = rel_diff(&vars[name].grad(), &tensor(&case[&format!("grad.{name}")]));
        assert!(d < 1e-4, "gradient of {name} differs by {d:e} (relative)");
    }
    for name in ["bn.running_mean", "bn.running_var"] {
        let d = rel_diff(&vars[name], &tensor(&case[&format!("after.{name}")]));
        assert!(d < 1e-5, "{name} after one training batch differs by {d:e}");
    }
    let eval = tch::no_grad(|| head.forward_t(&input, false)).expect("valid shapes");
    let d = rel_diff(&eval, &tensor(&case["eval_mean"]));
    assert!(d < 1e-4, "eval-mode mean differs by {d:e}");
}

#[test]
fn wrong_input_shapes_are_errors_not_aborts() {
    let dims = HeadDims { feature_dim: 512, proprio_dim: 16, hidden_dim: 32, action_dim: 7 };
    let head = Head::new(dims, Device::Cpu);
    let err = head
        .forward_t(&Tensor::zeros([4, 100], (tch::Kind::Float, Device::Cpu)), false)
        .expect_err("wrong width");
    assert!(err.to_string().contains("[N, 528]"), "{err}");
    let x = Tensor::zeros([4, 528], (tch::Kind::Float, Device::Cpu));
    let err = head
        .nll(&x, &Tensor::zeros([4, 6], (tch::Kind::Float, Device::Cpu)), true)
        .expect_err("wrong action width");
    assert!(err.to_string().contains("actions have shape"), "{err}");
    assert!(
        head.forward_t(&x.narrow(0, 0, 1), true).is_err(),
        "BatchNorm training on one sample must be refused"
    );
}
